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
The file is flushed after every rollout, so an interrupted run keeps what it finished.
Open it with `rerun rollouts.rrd`.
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
METRIC_STYLE = {"chamfer_l2": (235, 190, 40), "chamfer_sq": (120, 200, 240), "image_mse": (220, 100, 200)}


def entity_name(method: str) -> str:
    """Method names like 'deform_wm[learned]' -> 'deform_wm_learned_' (Rerun path-safe)."""
    return re.sub(r"[^A-Za-z0-9_\-]", "_", method)


def build_blueprint(methods: list[str], num_goals: int) -> rrb.Blueprint:
    """One tab per method; one row per goal: goal image, camera, 3D scene, metric and action plots."""
    tabs = []
    for m in methods:
        rows = []
        for k in range(num_goals):
            o = f"{entity_name(m)}/goal_{k}"
            rows.append(rrb.Horizontal(
                rrb.Spatial2DView(origin=f"{o}/goal_image", name=f"goal {k}"),
                rrb.Spatial2DView(origin=f"{o}/camera", name=f"achieved {k}"),
                rrb.Spatial3DView(origin=f"{o}/world", name=f"particles {k} (yellow achieved, blue goal)"),
                rrb.TimeSeriesView(origin=f"{o}/metrics", name=f"metrics {k}"),
                rrb.TimeSeriesView(origin=f"{o}/action", name=f"action {k}"),
                rrb.BarChartView(origin=f"{o}/plan/cem_cost_by_iter", name=f"CEM best cost per iteration {k}"),
            ))
        tabs.append(rrb.Vertical(*rows, name=m))
    return rrb.Blueprint(rrb.Tabs(*tabs), collapse_panels=True)


class RolloutRecorder:
    """Writes the recording to `path`; one instance per evaluation run."""

    def __init__(self, path: str | Path, methods: list[str], num_goals: int, n_particles: int,
                 max_points: int = 2000, jpeg_quality: int = 85, recording_id: str = "deform_wm_eval"):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.jpeg_quality = jpeg_quality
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
        for name, colour in METRIC_STYLE.items():  # the same colour for a metric in every plot
            rec.log(f"{root}/metrics/{name}", rr.SeriesLines(names=[name], colors=[colour]), static=True)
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
