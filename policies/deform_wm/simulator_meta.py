"""The dataset's and the checkpoint's simulator metadata, read without the simulator package.

deform-export writes ``<root>/meta/deform_sim.json``: the simulator, gripper and render settings
of the episodes (``export``) and the camera geometry of the images (``camera``). The policy reads
the camera geometry from it when it is built for training, and copies the whole of it into its
checkpoint as ``pretrained_model/deform_sim.json``, so an evaluation never has to find the dataset.

Camera contract (the renderer's, ``deform_dataset/render.py``): a top-down orthographic view of
``view_size`` m of floor centred on the world origin; image columns run along +x, rows along -y
(the top of the image is +y).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

DATASET_SIM_FILE = "meta/deform_sim.json"
CHECKPOINT_SIM_FILE = "deform_sim.json"
IMAGE_FRAME = {"centre_xy": [0.0, 0.0], "right": "+x", "down": "-y"}  # the only frame the policy implements


def read_simulator_meta(path: str | Path) -> dict | None:
    """A deform_sim.json (a dataset root, a checkpoint folder, or the file) ->
    {"sim", "grip", "render", "camera", "_path"}; None if there is none."""
    path = Path(path)
    if path.is_dir():
        path = next((p for p in (path / DATASET_SIM_FILE, path / CHECKPOINT_SIM_FILE) if p.is_file()), path / DATASET_SIM_FILE)
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None
    export = data.get("export", data)  # deform-export: {"export": ExportConfig.fingerprint(), "camera": ...}
    missing = [k for k in ("sim", "grip", "render") if k not in export]
    if missing:
        raise ValueError(f"{path}: no {missing} settings (expected deform-export's 'export' block with sim, grip, render)")
    render = export["render"]
    # Exports from before the 'camera' block were all made by the same renderer: its view and frame.
    camera = data.get("camera") or {"view_size": render["view_size"], "image_size": render["out_size"], **IMAGE_FRAME}
    return {k: export[k] for k in ("sim", "grip", "render")} | {"camera": camera, "_path": str(path)}


def check_camera(camera: dict, where: str) -> None:
    for key, value in IMAGE_FRAME.items():
        if camera.get(key) != value:
            raise ValueError(f"{where}: camera.{key}={camera.get(key)!r}, but the policy's gripper-frame features "
                             f"assume {value!r} (the renderer's top-down frame)")
    if not float(camera.get("view_size", 0)) > 0:
        raise ValueError(f"{where}: camera.view_size={camera.get('view_size')!r}: expected > 0 m")


def write_simulator_meta(meta: dict, folder: Path) -> Path:
    path = Path(folder) / CHECKPOINT_SIM_FILE
    path.write_text(json.dumps({k: v for k, v in meta.items() if k != "_path"}, indent=2) + "\n")
    return path


def cell_centres_world(view_size: float, cells: int) -> np.ndarray:
    """World (x, y) in m of the centres of a cells x cells grid over the image, raster order
    (rows from +y down, columns along +x): where a patch of an encoder sees the floor."""
    centres = (np.arange(cells) + 0.5) * view_size / cells - view_size / 2
    xs, ys = np.meshgrid(centres, -centres)  # row i is at y = -centres[i]
    return np.stack([xs.ravel(), ys.ravel()], axis=1)
