"""Component columns straight from Arrow, in the shapes `send_columns` and static `log` take."""

from __future__ import annotations

import functools

import numpy as np
import pyarrow as pa
import rerun as rr

from carf_data.core.errors import CarfError
from carf_data.view.paths import STEP_TIMELINE, TIME_TIMELINE


def times(step: np.ndarray, time_ns: np.ndarray) -> list[rr.TimeColumn]:
    return [rr.TimeColumn(STEP_TIMELINE, sequence=step),
            rr.TimeColumn(TIME_TIMELINE, duration=np.asarray(time_ns, "timedelta64[ns]"))]


# Rerun's archetype constructors and `Archetype.columns` convert their inputs in Python (a list
# comprehension per blob or strip, validators per field): at 150 frames and a dozen entities per
# episode that was most of the logging time. These helpers build the same Arrow arrays from numpy
# in a few vectorised calls and hand them over with the archetype's own component descriptors, so
# the chunks written are the ones `rr.<Archetype>.columns(...)` would have made.
class Column:
    """A component column (one list of values per row), in the shape `send_columns` takes."""

    __slots__ = ("array", "descriptor")

    def __init__(self, descriptor: rr.ComponentDescriptor, array: pa.Array):
        self.descriptor, self.array = descriptor, array

    def component_descriptor(self) -> rr.ComponentDescriptor:
        return self.descriptor

    def as_arrow_array(self) -> pa.Array:
        return self.array


class _Batch:
    """One component batch (all instances of one static row)."""

    __slots__ = ("array",)

    def __init__(self, array: pa.Array):
        self.array = array

    def as_arrow_array(self) -> pa.Array:
        return self.array


class Static:
    """A static row of an archetype from Arrow batches: what `rec.log(path, rr.<Archetype>(...), static=True)` logs."""

    def __init__(self, archetype: type, **values):
        self.batches = [rr.DescribedComponentBatch(_Batch(_arrow(archetype, k, v)), component(archetype, k)[0])
                        for k, v in values.items()]

    def as_component_batches(self) -> list:
        return self.batches


@functools.cache
def component(archetype: type, name: str) -> tuple[rr.ComponentDescriptor, pa.DataType]:
    """Descriptor and Arrow type of field ``name`` of ``archetype``, as rerun's own logging names them."""
    batch = next(f for f in archetype.__attrs_attrs__ if f.name == name).converter.__self__
    descr = rr.ComponentDescriptor(f"{archetype.archetype_short_name()}:{name}", component_type=batch._COMPONENT_TYPE,
                                   archetype=archetype.archetype())
    return descr, batch._ARROW_DATATYPE


def _arrow(archetype: type, name: str, values) -> pa.Array:
    """``values`` (numpy, a list, or Arrow already) as the component's Arrow type."""
    typ = component(archetype, name)[1]
    if isinstance(values, pa.Array):
        return values if values.type == typ else values.cast(typ)
    if pa.types.is_fixed_size_list(typ):  # Vec3D-like: (N, 3) floats
        return arrow_vec3(np.asarray(values), typ)
    if isinstance(values, np.ndarray):
        return pa.array(values.astype(typ.to_pandas_dtype(), copy=False), typ)
    return pa.array(values if isinstance(values, (list, tuple)) else [values], typ)


def arrow_vec3(points: np.ndarray, typ: pa.DataType) -> pa.Array:
    flat = np.ascontiguousarray(points, np.float32).reshape(-1)
    return pa.FixedSizeListArray.from_arrays(pa.array(flat, pa.float32()), type=typ)


def col(archetype: type, name: str, values, offsets: np.ndarray | None = None) -> Column:
    """A column of ``archetype.name``: one value per row, or rows split at ``offsets`` (int32, leading 0)."""
    arr = _arrow(archetype, name, values)
    if offsets is None:
        offsets = np.arange(len(arr) + 1, dtype=np.int32)
    return Column(component(archetype, name)[0], pa.ListArray.from_arrays(pa.array(offsets, pa.int32()), arr))


def blobs(binary: pa.Array, episode_id: str) -> pa.Array:
    """One episode's frames (Arrow large_binary, maybe a slice of a batch's) as rerun blobs
    (list<uint8>, int32 offsets), sharing the bytes: no copy and no Python per blob."""
    if binary.type != pa.large_binary():
        binary = binary.cast(pa.large_binary())
    if binary.null_count:
        raise CarfError(f"{binary.null_count} frame(s) have no image bytes", episode=episode_id,
                        hint="re-run `carf ingest`")
    _, offsets, data = binary.buffers()
    off = np.frombuffer(offsets, np.int64, count=len(binary) + 1, offset=binary.offset * 8)
    start, size = int(off[0]), int(off[-1] - off[0])
    if size >= 2**31:  # rerun's blobs have 32-bit offsets
        raise CarfError(f"a camera's frames of this episode take {size / 2**30:.1f} GiB (rerun's limit is 2 GiB)",
                        episode=episode_id, hint="pass fewer --episode or ingest smaller frames")
    values = pa.Array.from_buffers(pa.uint8(), size, [None, data.slice(start, size)])
    return pa.ListArray.from_arrays(pa.array((off - start).astype(np.int32)), values,
                                    type=component(rr.EncodedImage, "blob")[1])


def scalars(values: np.ndarray) -> Column:
    return col(rr.Scalars, "scalars", np.asarray(values, np.float64))
