"""The default layouts of the segment viewer (Rerun blueprints).

Episode layout (every episode recording of the ``carf`` application)::

    +----------------------+------------------------------+------------------+
    | 3D: end-effector     | importance g, tau1, tau2     | segment events   |
    | path by class        |  (line colour = class)       | (class, span, g) |
    +----------------------+------------------------------+------------------+
    | camera(s)            | progress: predicted / label  | histogram of g   |
    |                      | gripper + subtask boundaries | with tau1, tau2  |
    +----------------------+------------------------------+------------------+

The three time series share the x axis (linked), so scrubbing one scrubs all. The left panel is
left open: its recording list is how a user steps from one episode to the next.

Dataset layout (the ``carf_dataset`` application): the histogram, class counts per episode, the
segment list and a summary.
"""

from __future__ import annotations

import rerun.blueprint as rrb

from carf_data.view import paths as P
from carf_data.view.hist import HIST_HEIGHT, HIST_WIDTH

_LINKED_X = rrb.TimeAxis(link=rrb.components.LinkAxis.LinkToGlobal)


def _log_columns(timeline: str) -> rrb.TextLogColumns:
    """Time, level (= class) and text; the entity path column only takes room."""
    return rrb.TextLogColumns(
        timeline_columns=[rrb.encodings.TimelineColumn(timeline)],
        text_log_columns=[rrb.encodings.TextLogColumn("LogLevel"), rrb.encodings.TextLogColumn("Body"),
                          rrb.encodings.TextLogColumn("EntityPath", visible=False)],
    )


_HIST_BOUNDS = rrb.VisualBounds2D(x_range=[-4.0, HIST_WIDTH + 4.0], y_range=[-HIST_HEIGHT * 1.42, 9.0])


def _histogram_view() -> rrb.Spatial2DView:
    return rrb.Spatial2DView(origin=P.HISTOGRAM, name="histogram of g (all failed chunks)", visual_bounds=_HIST_BOUNDS)


def episode_blueprint(cameras: list[str], has_world: bool = True, has_lanes: bool = False) -> rrb.Blueprint:
    """3D path, camera, the stacked time series and the segment list, all visible at once;
    ``has_lanes``: the class lanes (scorer over person) under g, when the view has annotations."""
    space: list = []
    if has_world:
        space.append(rrb.Spatial3DView(origin=P.WORLD, name="end-effector path (colour = class)"))
    if cameras:
        cams = [rrb.Spatial2DView(origin=P.camera_entity(c), name=f"camera {c}") for c in cameras]
        space.append(cams[0] if len(cams) == 1 else rrb.Tabs(*cams))
    lanes = [rrb.TimeSeriesView(origin=P.LANES, name="class: scorer (top) · person (bottom)", axis_x=_LINKED_X,
                                axis_y=rrb.ScalarAxis(range=[-0.6, 1.6]),
                                plot_legend=rrb.PlotLegend(visible=False))] if has_lanes else []
    series = rrb.Vertical(
        rrb.TimeSeriesView(origin=P.IMPORTANCE, name="importance g with τ1, τ2 (colour = class)", axis_x=_LINKED_X,
                           plot_legend=rrb.PlotLegend(corner="RightBottom")),
        *lanes,
        rrb.TimeSeriesView(origin=P.PROGRESS, name="progress", axis_x=_LINKED_X,
                           axis_y=rrb.ScalarAxis(range=[-0.05, 1.05]), plot_legend=rrb.PlotLegend(corner="LeftTop")),
        rrb.TimeSeriesView(origin=P.GRIPPER, name="gripper and subtask boundaries", axis_x=_LINKED_X,
                           axis_y=rrb.ScalarAxis(range=[-0.1, 1.25]), plot_legend=rrb.PlotLegend(corner="LeftTop")),
        row_shares=[2.2, *([0.6] if has_lanes else []), 1, 1],
    )
    side = rrb.Vertical(
        rrb.TextLogView(origin=P.EVENTS, name="segments and events", columns=_log_columns(P.STEP_TIMELINE)),
        _histogram_view(),
        row_shares=[1, 1],
    )
    columns = [rrb.Vertical(*space, row_shares=[1.1, 1][: len(space)])] if space else []
    main = rrb.Horizontal(*columns, series, side, column_shares=([1.1] if space else []) + [1.6, 1.0])
    return rrb.Blueprint(
        main,
        rrb.BlueprintPanel(state="expanded"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline=P.STEP_TIMELINE),
        auto_views=False,
    )


def dataset_blueprint(has_annotations: bool = False) -> rrb.Blueprint:
    """Histogram with thresholds, class counts per episode, the segment list, the summary (and,
    with annotations, where person and scorer disagree)."""
    docs = [rrb.TextDocumentView(origin=P.DATASET_SUMMARY, name="summary")]
    if has_annotations:
        docs.append(rrb.TextDocumentView(origin=P.DATASET_DISAGREEMENTS, name="person vs scorer, per episode"))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                _histogram_view(),
                rrb.TimeSeriesView(origin=P.DATASET_COUNTS, name="chunks per class, per episode (x = episode)",
                                   plot_legend=rrb.PlotLegend(corner="LeftTop")),
                row_shares=[1.2, 1],
            ),
            rrb.Vertical(
                rrb.TextLogView(origin=P.DATASET_SEGMENTS, name="segments (episode = recording name)",
                                columns=_log_columns(P.EPISODE_TIMELINE)),
                rrb.Tabs(*docs) if len(docs) > 1 else docs[0],
                row_shares=[1.4, 1],
            ),
            column_shares=[1, 1.2],
        ),
        rrb.BlueprintPanel(state="expanded"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline=P.EPISODE_TIMELINE),
        auto_views=False,
    )
