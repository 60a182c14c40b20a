"""The experiment file: one TOML that says everything an experiment runs.

```toml
[experiment]
name = "pick_place"                 # the results go to <results>/ (relative to this file)
results = "results/pick_place"
methods = ["success_only", "all_data", "cgfm", "carf", "attract_only", "repel_only", "carf_chunk", "carf_soft"]
seeds = [0, 1, 2]                   # training seeds: every method trains once per seed
scenes = 200                        # evaluation rollouts per run, the same scenes for every run
eval_seed = 1000                    # the test scenes: carf eval's --seed
calibration_seed = 2000             # the calibration's scenes (carf eval's --seed), disjoint from the test
                                    # scenes (checked); default eval_seed + 1
steps = 2000                        # optimiser steps per run, the same for every method
record_seed = 0                     # carf sim record's --seed
baseline = "table2.toml"            # optional: success_only's records come from this experiment file
                                    # (then methods leaves success_only out); see below

[[task]]
name = "pick_place"                 # a carf sim task (or metaworld/<env>-v3)
successes = 20                      # successful demonstrations
injected = 20                       # injected (FailGen-style) failures, every kind in turn
natural = 20                        # natural failures of the near-miss expert
settings = ["continue", "stop"]     # the failure settings: one dataset each
calibrate = [10, 20, 30]            # success counts `carf experiment calibrate` tries (success_only)
label_args = []                     # extra options for `carf label` / `carf score` on this task's datasets
score_args = []                     # (part of the datasets' fingerprint)
steps = 6000                        # optional: this task's budget (every method alike), else [experiment] steps
train = { batch_size = 256 }        # optional: TrainConfig fields for this task's runs (every method alike)
failures = ["translation"]          # optional: the injected kinds recorded (default: the task's own, in turn;
                                    # the keypoint perturbations only when named)
translation_range = [0.005, 0.01]   # optional: the translation kind's magnitude, MIN and MAX metres (default:
                                    # carf sim record's --translation-range); part of the recordings' fingerprint
images = true                       # optional: record the task's camera ("front", at image_size px) for a
image_size = 64                     # camera policy: train = { cameras = ["front"] } (default: no images)
cameras = ["front", "wrist"]        # optional, with images: the cameras recorded (default: carf sim record's,
                                    # "front"); part of the recordings' fingerprint only when given

[train.attract_only]                # optional: one method's own options (here in every task)
batch_size = 130

[method.carf_pipeline]              # optional: a method of this experiment = a training method (loss) on a
loss = "carf"                       # dataset variant of each cell, labelled / scored with these options
label_args = ["--kinds", "flip,object_offset"]  # over the task's own label_args / score_args
score_args = ["--object-state"]

[method.carf_l2_1]                  # optional: a method = a loss with training options of its own, on the
loss = "carf"                       # cell's dataset (no label / score options: no dataset variant)
train = { lambda2 = 1.0 }
```

``[method.<name>]``: an experiment method that trains with ``loss`` (a `carf train --method`) on a dataset of
its own per cell, made from the cell's recordings with the task's ``label_args`` / ``score_args`` followed by
the method's (``data/<cell>/dataset+<name>/``; the cell's normalisation, fitted on the same successful
episodes, is shared). Its runs resolve their training options as ``loss``'s do and are recorded under the
method's name. Methods without such a table share the cell's dataset, as before.

``[train]`` (optional) overrides TrainConfig fields (``hidden``, ``lr``, ...) for every run alike; a task's
own ``train`` goes over it for that task's runs. Inside either, a sub-table named after a method
(``[train.carf]``, ``train = { carf = { lr = 5e-4 } }``) or a setting (``stop = {...}``) holds options for
that method's or that setting's runs only, and a setting's table may hold method tables in turn
(``stop = { carf = {...} }``). The more specific wins: for task T, setting S, method M the options are
[train], [train.S], [train.M], [train.S.M], then T's train, its S, its M, its S.M. The options in
[train] and a task's own ``train`` are what every run of a cell shares (its defaults); a method's or a
setting's options are a *variant*, and the record's path names each of them (``carf-s0+lr=0.0005.json``),
so a variant never overwrites or stales another record.

``baseline``: an experiment that varies a few methods pairs them against another experiment's
success_only records instead of training success_only again: the other file must have the same cells
(task, setting, success count), seeds and scenes (checked when the report pairs them).
A key that is not known is one error line naming the file, the table and the key, with the nearest
known key.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import tomllib

from carf_data.core.errors import CarfError
from carf_train.config import METHODS, SUCCESS_ONLY, TrainConfig
from carf_train.sim.failures import EPISODE_MODES

__all__ = ["EPISODE_MODES", "ExperimentConfig", "MethodSpec", "TaskSpec", "load", "own_options", "resolve_train"]


@dataclass(frozen=True)
class TaskSpec:
    name: str
    successes: int
    injected: int = 0
    natural: int = 0
    settings: tuple[str, ...] = EPISODE_MODES
    calibrate: tuple[int, ...] = ()
    natural_sigma: float = 0.012  # the near-miss expert's grasp-point error (m)
    label_args: tuple[str, ...] = ()  # extra `carf label` options for this task's datasets
    score_args: tuple[str, ...] = ()  # extra `carf score` options (e.g. a scorer remedy)
    steps: int | None = None  # this task's optimiser steps per run (every method alike); None: [experiment] steps
    train: dict[str, Any] = field(default_factory=dict)  # TrainConfig fields over [train], for this task's runs
    failures: tuple[str, ...] = ()  # the injected failure kinds to record (empty: the task's defaults, in turn)
    images: bool = False  # record the task's camera ("front") for a camera policy (train = { cameras = [...] })
    image_size: int | None = None  # the recorded frames' size (px); None: carf sim record's default
    cameras: tuple[str, ...] = ()  # the cameras recorded (with images); empty: carf sim record's default
    # the keypoint translation's magnitude (m), min and max (issue 28 item 2: a sweep down to near misses);
    # None: carf sim record's default (FailureConfig.translation_min / translation_max)
    translation_range: tuple[float, float] | None = None


@dataclass(frozen=True)
class MethodSpec:
    """``[method.<name>]``: a training method with options of its own: a dataset variant labelled / scored
    with extra options, and / or training options over the ones its loss resolves to."""

    name: str
    loss: str  # the training method (TrainConfig.method)
    label_args: tuple[str, ...] = ()  # after the task's label_args
    score_args: tuple[str, ...] = ()  # after the task's score_args
    train: dict[str, Any] = field(default_factory=dict)  # TrainConfig fields over everything else, e.g. lambda2

    @property
    def has_dataset(self) -> bool:
        """Whether its runs need a dataset of their own (label or score options of their own)."""
        return bool(self.label_args or self.score_args)


@dataclass(frozen=True)
class ExperimentConfig:
    path: Path  # the experiment file
    name: str
    results: Path  # absolute
    methods: tuple[str, ...]
    seeds: tuple[int, ...]
    scenes: int
    eval_seed: int
    steps: int
    record_seed: int = 0
    tasks: tuple[TaskSpec, ...] = ()
    train: dict[str, Any] = field(default_factory=dict)
    calibration_seed: int | None = None  # None: eval_seed + 1
    baseline_from: Path | None = None  # another experiment file whose success_only records this one pairs against
    method_specs: dict[str, MethodSpec] = field(default_factory=dict)  # [method.<name>] tables

    def loss(self, method: str) -> str:
        """The training method a method of this experiment trains with (itself, or its [method] table's loss)."""
        spec = self.method_specs.get(method)
        return method if spec is None else spec.loss

    @property
    def baseline(self) -> str:
        return SUCCESS_ONLY

    @property
    def calibration_scenes_seed(self) -> int:
        """The seed of the calibration's scenes (carf eval's --seed): never the test scenes'."""
        return self.eval_seed + 1 if self.calibration_seed is None else self.calibration_seed

    def baseline_experiment(self) -> ExperimentConfig:
        """The experiment whose success_only records the comparisons use: this one, or ``baseline``'s."""
        return self if self.baseline_from is None else load(self.baseline_from)


_EXPERIMENT_KEYS = {"name": str, "results": str, "methods": list, "seeds": list, "scenes": int, "eval_seed": int,
                    "steps": int, "record_seed": int, "calibration_seed": int, "baseline": str}
_REQUIRED = ("name", "methods", "seeds", "scenes", "eval_seed", "steps")
_TASK_KEYS = {"name": str, "successes": int, "injected": int, "natural": int, "settings": list, "calibrate": list,
              "natural_sigma": float, "label_args": list, "score_args": list, "steps": int, "train": object,
              "failures": list, "images": bool, "image_size": int, "translation_range": list,
              "cameras": list}
_TRAIN_KEYS = {f.name for f in fields(TrainConfig)} - {"method", "seed", "steps", "epochs", "extra"}


def own_options(table: dict[str, Any] | None) -> dict[str, Any]:
    """A train table's own TrainConfig fields: without its method and setting tables."""
    return {k: v for k, v in (table or {}).items() if k not in (*EPISODE_MODES, *METHODS)}


def resolve_train(table: dict[str, Any], setting: str, method: str) -> dict[str, Any]:
    """A train table's options for one (setting, method): its own fields, then the setting's, the method's,
    and the setting's method's (the more specific wins)."""
    own = own_options
    at_setting = table.get(setting) or {}
    return {**own(table), **own(at_setting), **own(table.get(method)), **own(at_setting.get(method))}


def _err(path: Path, msg: str, hint: str | None = None) -> CarfError:
    return CarfError(msg, path=str(path), hint=hint)


def _check_keys(path: Path, where: str, table: dict[str, Any], known) -> None:
    for key in table:
        if key not in known:
            near = difflib.get_close_matches(key, list(known), n=1)
            raise _err(path, f"unknown key {key!r} in {where}",
                       f"did you mean {near[0]!r}?" if near else f"known keys: {', '.join(sorted(known))}")


def _typed(path: Path, where: str, key: str, value: Any, kind: type) -> Any:
    ok = isinstance(value, kind) and not (kind is int and isinstance(value, bool))
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if not ok:
        raise _err(path, f"{where} {key} = {value!r} must be a {kind.__name__}")
    return value


def _train_table(path: Path, where: str, table: Any, under: dict[str, Any] | None = None,
                 nested: tuple[str, ...] = (*EPISODE_MODES, *METHODS)) -> dict[str, Any]:
    """A table of TrainConfig fields, with method and setting sub-tables (``nested``), checked key by key
    and then (over ``under``, the file's [train]) by TrainConfig itself, for every (setting, method)."""
    if not isinstance(table, dict):
        raise _err(path, f"{where} must be a table of training options", "e.g. train = { batch_size = 256 }")
    for key, value in table.items():
        if key in nested:
            if not isinstance(value, dict):
                raise _err(path, f"{where}.{key} must be a table of training options for {key}",
                           f"e.g. {key} = {{ batch_size = 130 }}")
            _train_table(path, f"{where}.{key}", value, None, METHODS if key in EPISODE_MODES else ())
        elif isinstance(value, dict) and key not in _TRAIN_KEYS:
            near = difflib.get_close_matches(key, list(nested), n=1)
            raise _err(path, f"{where}.{key}: {key!r} is neither a method nor a setting",
                       f"did you mean {near[0]!r}?" if near else f"use a method ({', '.join(METHODS)}) or a "
                       f"setting ({', '.join(EPISODE_MODES)})")
    _check_keys(path, where, {k: v for k, v in table.items() if k not in nested}, _TRAIN_KEYS)
    for setting in EPISODE_MODES:
        for method in METHODS:
            try:  # the values themselves: TrainConfig's own checks
                TrainConfig(**{**resolve_train(under or {}, setting, method), **resolve_train(table, setting, method)})
            except (TypeError, CarfError) as ex:
                raise _err(path, f"{where}: {ex}") from None
    return dict(table)


def load(path: str | Path) -> ExperimentConfig:
    """Read and validate an experiment file (every mistake is one CarfError naming the key)."""
    path = Path(path)
    if not path.is_file():
        raise _err(path, "no such experiment file", "pass the path of a TOML file, e.g. experiments/pick_place.toml")
    try:
        doc = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise _err(path, f"is not valid TOML: {e}") from None
    _check_keys(path, "the file", doc, ("experiment", "task", "train", "method"))
    specs = _method_specs(path, doc.get("method", {}))
    exp = doc.get("experiment")
    if not isinstance(exp, dict):
        raise _err(path, "has no [experiment] table", "see docs/results.md for an example")
    _check_keys(path, "[experiment]", exp, _EXPERIMENT_KEYS)
    for key in _REQUIRED:
        if key not in exp:
            raise _err(path, f"[experiment] has no {key!r}")
    e = {k: _typed(path, "[experiment]", k, v, _EXPERIMENT_KEYS[k]) for k, v in exp.items()}
    methods = tuple(e["methods"])
    for m in methods:
        if m not in METHODS and m not in specs:
            known = [*METHODS, *specs]
            near = difflib.get_close_matches(str(m), known, n=1)
            raise _err(path, f"[experiment] methods: unknown method {m!r}",
                       f"did you mean {near[0]!r}?" if near else f"use {', '.join(known)}, or define it in "
                       f"[method.{m}]")
    unused = sorted(set(specs) - set(methods))
    if unused:
        raise _err(path, f"[method.{unused[0]}] is defined but not in [experiment] methods", "add it or remove the table")
    baseline_from = None
    if "baseline" in e:
        baseline_from = (path.parent / e["baseline"]).resolve()
        if baseline_from == path.resolve():
            raise _err(path, "[experiment] baseline names this file itself", "leave baseline out")
        if SUCCESS_ONLY in methods:
            raise _err(path, "[experiment] methods lists success_only and baseline takes it from "
                       f"{e['baseline']}", "leave success_only out of methods, or leave baseline out")
        other = load(baseline_from)  # its own mistakes are its own error lines
        if SUCCESS_ONLY not in other.methods:
            raise _err(path, f"[experiment] baseline {e['baseline']} does not run success_only")
        if (other.eval_seed, other.scenes) != (e["eval_seed"], e["scenes"]):
            raise _err(path, f"[experiment] baseline {e['baseline']} is evaluated on other scenes (eval_seed = "
                       f"{other.eval_seed}, scenes = {other.scenes}): nothing pairs",
                       f"use eval_seed = {other.eval_seed} and scenes = {other.scenes}")
    elif SUCCESS_ONLY not in methods:
        raise _err(path, "[experiment] methods must include success_only (every comparison is against it)",
                   "or take its records from another experiment: baseline = \"other.toml\"")
    if len(set(methods)) != len(methods):
        raise _err(path, "[experiment] methods lists a method twice")
    seeds = tuple(e["seeds"])
    if not seeds or not all(isinstance(s, int) and not isinstance(s, bool) for s in seeds) or len(set(seeds)) != len(seeds):
        raise _err(path, "[experiment] seeds must be distinct integers")
    for key in ("scenes", "steps"):
        if e[key] < 1:
            raise _err(path, f"[experiment] {key} must be >= 1")
    train = _train_table(path, "[train]", doc.get("train", {}))
    tasks_doc = doc.get("task", [])
    if not isinstance(tasks_doc, list) or not tasks_doc:
        raise _err(path, "has no [[task]]", "add at least one [[task]] table")
    tasks = []
    for i, t in enumerate(tasks_doc):
        where = f"[[task]] #{i + 1}"
        _check_keys(path, where, t, _TASK_KEYS)
        if "name" not in t or "successes" not in t:
            raise _err(path, f"{where} needs name and successes")
        v = {k: _typed(path, where, k, x, _TASK_KEYS[k]) for k, x in t.items()}
        settings = tuple(v.get("settings", EPISODE_MODES))
        bad = [s for s in settings if s not in EPISODE_MODES]
        if bad or not settings:
            raise _err(path, f"{where} settings: unknown setting {bad[0] if bad else '(none)'!r}",
                       f"use {' and/or '.join(EPISODE_MODES)}")
        counts = [v["successes"], v.get("injected", 0), v.get("natural", 0), *v.get("calibrate", [])]
        if any(not isinstance(c, int) or c < 0 for c in counts) or v["successes"] < 1:
            raise _err(path, f"{where}: successes must be >= 1 and injected, natural, calibrate >= 0")
        if v.get("image_size") is not None and not v.get("images", False):
            raise _err(path, f"{where} image_size needs images = true", "record the camera with images = true")
        cams = v.get("cameras", [])
        if cams and not v.get("images", False):
            raise _err(path, f"{where} cameras needs images = true", "record the cameras with images = true")
        if not all(isinstance(c, str) and c for c in cams) or len(set(cams)) != len(cams):
            raise _err(path, f"{where} cameras = {cams!r} must be distinct camera names", 'e.g. cameras = ["front", "wrist"]')
        if not 8 <= v.get("image_size", 8) <= 512:
            raise _err(path, f"{where} image_size = {v['image_size']} must be 8..512 px")
        if v.get("steps", 1) < 1:
            raise _err(path, f"{where} steps must be >= 1")
        if v.get("injected", 0) + v.get("natural", 0) < 1:
            raise _err(path, f"{where} has no failed episodes", "give injected and/or natural > 0")
        tr = v.get("translation_range")
        if tr is not None and (len(tr) != 2 or not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                       for x in tr) or not 0 <= tr[0] <= tr[1] < 1):
            raise _err(path, f"{where} translation_range = {tr!r} must be [MIN, MAX] metres, 0 <= MIN <= MAX < 1",
                       "e.g. translation_range = [0.005, 0.01]")
        tasks.append(TaskSpec(name=v["name"], successes=v["successes"], injected=v.get("injected", 0),
                              natural=v.get("natural", 0), settings=settings,
                              calibrate=tuple(v.get("calibrate", ())),
                              natural_sigma=v.get("natural_sigma", TaskSpec.natural_sigma),
                              label_args=tuple(str(a) for a in v.get("label_args", ())),
                              score_args=tuple(str(a) for a in v.get("score_args", ())), steps=v.get("steps"),
                              train=_train_table(path, f"{where} train", v.get("train", {}), train),
                              failures=_failure_kinds(path, where, v), images=v.get("images", False),
                              image_size=v.get("image_size"), cameras=tuple(cams),
                              translation_range=None if tr is None else (float(tr[0]), float(tr[1]))))
    names = [(t.name) for t in tasks]
    if len(set(names)) != len(names):
        raise _err(path, "a task is listed twice")
    for t in [*tasks, *specs.values()]:
        for a in (*t.label_args, *t.score_args):
            if a.startswith("--") and a.split("=")[0] in ("--out", "--force", "--retrain", "--view", "--serve", "--rrd"):
                raise _err(path, f"{'task' if isinstance(t, TaskSpec) else 'method'} {t.name}: {a} is set by the "
                           "experiment itself", "leave it out")
    results = path.parent / e.get("results", f"results/{e['name']}")
    exp = ExperimentConfig(path=path, name=e["name"], results=results.resolve(), methods=methods, seeds=seeds,
                           scenes=e["scenes"], eval_seed=e["eval_seed"], steps=e["steps"],
                           record_seed=e.get("record_seed", 0), tasks=tuple(tasks), train=dict(train),
                           calibration_seed=e.get("calibration_seed"), baseline_from=baseline_from,
                           method_specs=specs)
    if any(t.calibrate for t in tasks):
        _check_disjoint(exp)
    return exp


def _method_specs(path: Path, doc: Any) -> dict[str, MethodSpec]:
    """The [method.<name>] tables, checked: a name of its own, a known loss, lists of strings."""
    if not isinstance(doc, dict):
        raise _err(path, "[method] must hold one table per method", "e.g. [method.carf_pipeline] loss = \"carf\"")
    out = {}
    for name, t in doc.items():
        where = f"[method.{name}]"
        if not isinstance(t, dict):
            raise _err(path, f"{where} must be a table", 'e.g. loss = "carf"')
        if name in METHODS:
            raise _err(path, f"{where}: {name!r} is a training method already", "give the variant a name of its own")
        _check_keys(path, where, t, {"loss", "label_args", "score_args", "train"})
        loss = t.get("loss")
        if loss not in METHODS:
            near = difflib.get_close_matches(str(loss), METHODS, n=1)
            raise _err(path, f"{where} loss = {loss!r} is not a training method",
                       f"did you mean {near[0]!r}?" if near else f"use {', '.join(METHODS)}")
        args = {k: _typed(path, where, k, t.get(k, []), list) for k in ("label_args", "score_args")}
        if loss == SUCCESS_ONLY and (args["label_args"] or args["score_args"]):
            raise _err(path, f"{where}: success_only trains on no failed chunk, so a dataset variant changes nothing",
                       "use another loss")
        train = t.get("train", {})
        if not isinstance(train, dict) or any(isinstance(v, dict) for v in train.values()):
            raise _err(path, f"{where} train must be a table of training options", "e.g. train = { lambda2 = 1.0 }")
        _check_keys(path, f"{where} train", train, _TRAIN_KEYS)
        try:
            TrainConfig(**{**train, "method": loss})
        except (TypeError, CarfError) as ex:
            raise _err(path, f"{where} train: {ex}") from None
        out[name] = MethodSpec(name, loss, *(tuple(str(a) for a in args[k]) for k in ("label_args", "score_args")),
                               train=dict(train))
    return out


def _failure_kinds(path: Path, where: str, task: dict[str, Any]) -> tuple[str, ...]:
    """A task's ``failures``: kinds its expert supports (keypoint perturbations included), checked here."""
    from carf_train.sim.recorder import failure_kinds_for

    kinds = _typed(path, where, "failures", task.get("failures", []), list)
    if not kinds:
        return ()
    try:
        known = failure_kinds_for(task["name"], keypoint=True)
    except (KeyError, ValueError, ImportError, CarfError):
        return tuple(str(k) for k in kinds)  # the task's own error comes from the recorder, naming it
    for kind in kinds:
        if kind not in known:
            near = difflib.get_close_matches(str(kind), known, n=1)
            raise _err(path, f"{where} failures: {kind!r} is not a failure kind of {task['name']}",
                       f"did you mean {near[0]!r}?" if near else f"use {', '.join(known)}")
    return tuple(kinds)


def _check_disjoint(exp: ExperimentConfig) -> None:
    """The calibration chooses the success counts: on scenes the test never sees."""
    from carf_train.evaluate import episode_seeds

    cal = exp.calibration_scenes_seed
    shared = set(episode_seeds(cal, exp.scenes)) & set(episode_seeds(exp.eval_seed, exp.scenes))
    if shared:
        raise _err(exp.path, f"[experiment] calibration_seed = {cal} shares {len(shared)} of its {exp.scenes} "
                   f"scenes with the test scenes (eval_seed = {exp.eval_seed})", "choose another calibration_seed")
