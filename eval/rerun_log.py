"""The evaluation's Rerun recording: every rollout, grip by grip, in one .rrd file.

Entity layout, per method and goal (`<m>` is the method name made path-safe):
    <m>/goal_<k>/goal_image                   the goal's camera image (at grip 0, held)
    <m>/goal_<k>/camera                       the camera image after each grip (grip 0 = start)
    <m>/goal_<k>/world/particles              achieved particles (a fixed subsample, yellow)
    <m>/goal_<k>/world/goal_particles         the goal's particles (same subsample, blue; static)
    <m>/goal_<k>/world/fingers                the two finger cylinders at their closest
    <m>/goal_<k>/action                       the grip (x, y, z, r), one named series each
    <m>/goal_<k>/metrics/{chamfer_l2,chamfer_sq,image_mse}
    <m>/goal_<k>/plan/grip_<j>/cem_cost       best CEM cost per iteration on the `cem_iter` timeline
    <m>/goal_<k>/plan/cem_cost_by_iter        the same curve as a bar chart at grip j (the grip it planned)
Timelines: `grip` (0 before the first grip, j after grip j) and `cem_iter`.
The blueprint has a tab per goal with the methods side by side (see build_blueprint).
The file is flushed after every rollout, so an interrupted run keeps what it finished.
Open it with `rerun --bind 127.0.0.1 rollouts.rrd` (the viewer listens on 0.0.0.0 otherwise).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

ACHIEVED_RGB = (235, 190, 40)
GOAL_RGB = (60, 120, 235)
FINGER_RGB = (160, 160, 170)
ACTION_NAMES = ["x", "y", "z", "r"]
ACTION_COLORS = [(230, 80, 80), (80, 200, 80), (80, 140, 240), (220, 180, 60)]
METRIC_PLOTS = ("chamfer_l2", "chamfer_sq", "image_mse")  # one plot each, a line per method
METHOD_COLORS = [(235, 190, 40), (120, 200, 240), (220, 100, 200), (120, 220, 120), (240, 130, 60), (180, 180, 180)]


def entity_name(method: str) -> str:
    """Method names like 'deform_wm[learned]' -> 'deform_wm_learned_' (Rerun path-safe)."""
    return re.sub(r"[^A-Za-z0-9_\-]", "_", method)


def build_blueprint(methods: list[str], num_goals: int) -> rrb.Blueprint:
    """One tab per goal with the methods side by side, so a rollout is seen large at any goal count:
    a column per method (camera image over the 3D scene) beside the goal; below, one plot per metric
    with a line per method (each metric on its own axis: chamfer_sq ~1e-4 is flat on chamfer_l2's
    ~1e-2), and each method's actions and CEM costs."""
    tabs = []
    for k in range(num_goals):
        roots = [f"{entity_name(m)}/goal_{k}" for m in methods]
        goal = rrb.Vertical(rrb.Spatial2DView(origin=f"{roots[0]}/goal_image", name=f"goal {k}"),
                            rrb.Spatial3DView(origin=f"{roots[0]}/world", contents=["+ $origin/goal_particles"],
                                              name="goal particles"), name=f"goal {k}")
        columns = [rrb.Vertical(rrb.Spatial2DView(origin=f"{r}/camera", name=m),
                                rrb.Spatial3DView(origin=f"{r}/world", name=f"{m} (yellow) vs goal (blue)"), name=m)
                   for m, r in zip(methods, roots, strict=True)]
        metrics = [rrb.TimeSeriesView(origin="/", contents=[f"+ /{r}/metrics/{name}" for r in roots], name=name)
                   for name in METRIC_PLOTS]
        plans = rrb.Tabs(*[rrb.TimeSeriesView(origin=f"{r}/action", name=f"action {m}") for m, r in zip(methods, roots)],
                         *[rrb.BarChartView(origin=f"{r}/plan/cem_cost_by_iter", name=f"CEM cost {m}")
                           for m, r in zip(methods, roots)])
        tabs.append(rrb.Vertical(rrb.Horizontal(goal, *columns), rrb.Horizontal(*metrics, plans),
                                 row_shares=[3, 1], name=f"goal {k}"))
    return rrb.Blueprint(rrb.Tabs(*tabs), collapse_panels=True)


class RolloutRecorder:
    """Writes the recording to `path`; one instance per evaluation run."""

    def __init__(self, path: str | Path, methods: list[str], num_goals: int, n_particles: int,
                 max_points: int = 2000, jpeg_quality: int = 85, recording_id: str = "deform_wm_eval"):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.jpeg_quality = jpeg_quality
        self.methods = list(methods)
        # The same particle identities for goal and achieved: the 3D overlay compares like with like.
        rng = np.random.default_rng(0)
        self.subset = np.sort(rng.choice(n_particles, size=min(max_points, n_particles), replace=False))
        self.n_particles = n_particles
        self.rec = rr.RecordingStream("deform_wm_eval", recording_id=recording_id)
        self.rec.save(self.path, default_blueprint=build_blueprint(methods, num_goals))
        self._series_styled: set[str] = set()

    def _points(self, particles: np.ndarray) -> np.ndarray:
        if particles.shape[0] != self.n_particles:
            raise ValueError(f"rerun log: {particles.shape[0]} particles, the recording expects {self.n_particles}")
        return particles[self.subset]

    def _image(self, img: np.ndarray):
        return rr.Image(np.ascontiguousarray(img)).compress(jpeg_quality=self.jpeg_quality)

    def begin_rollout(self, method: str, goal_index: int, goal_image: np.ndarray, goal_particles: np.ndarray,
                      start_image: np.ndarray, start_particles: np.ndarray, metrics: dict[str, float]) -> str:
        """Static goal data and the grip-0 state (the untouched cube). Returns the rollout's entity root."""
        root = f"{entity_name(method)}/goal_{goal_index}"
        rec = self.rec
        rec.set_time("grip", sequence=0)
        # At grip 0 rather than static: it then shows at every later grip all the same, and a *static*
        # JPEG image made rerun 0.33.1's headless --screenshot-to hang (a raw static image did not).
        rec.log(f"{root}/goal_image", self._image(goal_image))
        rec.log(f"{root}/world/goal_particles",
                rr.Points3D(self._points(goal_particles), colors=GOAL_RGB, radii=0.0015), static=True)
        rec.log(f"{root}/action", rr.SeriesLines(names=ACTION_NAMES, colors=ACTION_COLORS), static=True)
        colour = METHOD_COLORS[self.methods.index(method) % len(METHOD_COLORS)]  # the same in every plot
        for name in METRIC_PLOTS:
            rec.log(f"{root}/metrics/{name}", rr.SeriesLines(names=[method], colors=[colour]), static=True)
        self._log_state(root, start_image, start_particles, None, metrics)
        return root

    def log_grip(self, root: str, grip_index: int, image: np.ndarray, particles: np.ndarray,
                 fingers: tuple[np.ndarray, float, float] | None, action: np.ndarray,
                 metrics: dict[str, float]) -> None:
        """State after grip `grip_index` (1-based) with the action that produced it."""
        self.rec.set_time("grip", sequence=grip_index)
        self.rec.log(f"{root}/action", rr.Scalars(np.asarray(action, np.float64).reshape(4)))
        self._log_state(root, image, particles, fingers, metrics)

    def _log_state(self, root, image, particles, fingers, metrics) -> None:
        rec = self.rec
        rec.log(f"{root}/camera", self._image(image))
        rec.log(f"{root}/world/particles", rr.Points3D(self._points(particles), colors=ACHIEVED_RGB, radii=0.0015))
        if fingers is not None:
            centers, radius, length = fingers
            centers = np.asarray(centers, np.float32).reshape(-1, 3)
            # Cylinders3D is centred on its axis midpoint, along +z: vertical fingers need no rotation.
            rec.log(f"{root}/world/fingers", rr.Cylinders3D(
                centers=centers, radii=[radius] * len(centers), lengths=[length] * len(centers),
                colors=FINGER_RGB))
        for name, value in metrics.items():
            rec.log(f"{root}/metrics/{name}", rr.Scalars(float(value)))

    def log_plan(self, root: str, grip_index: int, cem_costs) -> None:
        """The best cost after each CEM iteration of the plan made before grip `grip_index`."""
        costs = np.asarray(cem_costs, np.float64).reshape(-1)
        if costs.size == 0:  # --plan.iterations=0: the prior's best proposal, no CEM iterations to show
            return
        # A bar chart on the grip timeline shows the selected grip's curve; the cem_iter column
        # keeps each plan as its own plottable series.
        self.rec.set_time("grip", sequence=grip_index)
        self.rec.log(f"{root}/plan/cem_cost_by_iter", rr.BarChart(costs))
        rr.send_columns(f"{root}/plan/grip_{grip_index}/cem_cost",
                        indexes=[rr.TimeColumn("cem_iter", sequence=np.arange(len(costs)))],
                        columns=rr.Scalars.columns(scalars=costs), recording=self.rec)

    def end_rollout(self) -> None:
        self.rec.flush()

    def close(self) -> None:
        """Flush and detach the file sink so the .rrd gets its footer (`rerun rrd verify` needs it)."""
        self.rec.flush()
        self.rec.disconnect()
