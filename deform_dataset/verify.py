"""`deform-export --verify ROOT`: open every file of an export and check it against meta/info.json.

Both LeRobot datasets (<root>, and <root>_frames when present): the episode index, every data
parquet (rows, columns, shapes per episode), every video (decoded to the last frame: the frame
count and size must match). The particle sidecar: every particles/episode_XXXXXX.npz read in
full (a truncated zip fails its CRC), shapes against the episode lengths and meta/deform_sim.json,
actions equal to the dataset's. Prints a summary; exits non-zero when anything is wrong.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from deform_dataset.export import SIM_META, episode_file


def check_dataset(root: Path, problems: list[str]) -> dict:
    """Problems are appended as 'file: what is wrong'; returns what was checked."""
    import pandas as pd

    info_path = root / "meta" / "info.json"
    try:
        info = json.loads(info_path.read_text())
        episodes = pd.concat([pd.read_parquet(p) for p in sorted((root / "meta" / "episodes").glob("*/*.parquet"))])
    except (OSError, ValueError) as e:
        problems.append(f"{info_path.parent}: unreadable metadata ({e})")
        return {}
    episodes = episodes.sort_values("episode_index")
    if episodes["episode_index"].tolist() != list(range(info["total_episodes"])):
        problems.append(f"{root / 'meta/episodes'}: episodes {episodes['episode_index'].tolist()[:10]}..., "
                        f"info.json says total_episodes={info['total_episodes']}")
    if int(episodes["length"].sum()) != info["total_frames"]:
        problems.append(f"{info_path}: total_frames={info['total_frames']}, the episodes hold {episodes['length'].sum()}")
    values = {k: f for k, f in info["features"].items() if f["dtype"] not in ("video", "image")}
    videos = [k for k, f in info["features"].items() if f["dtype"] == "video"]
    for (chunk, file), eps in episodes.groupby(["data/chunk_index", "data/file_index"]):
        path = root / info["data_path"].format(chunk_index=chunk, file_index=file)
        try:
            data = pd.read_parquet(path)
        except (OSError, ValueError) as e:
            problems.append(f"{path}: {'missing' if not path.exists() else f'unreadable ({e})'}")
            continue
        for key, feat in values.items():
            if key not in data:
                problems.append(f"{path}: no column {key!r}")
            elif feat["shape"] != [1] and np.stack(data[key].to_numpy()).shape[1:] != tuple(feat["shape"]):
                problems.append(f"{path}: {key} has shape {np.stack(data[key].to_numpy()).shape[1:]}, "
                                f"info.json says {tuple(feat['shape'])}")
        counts = data.groupby("episode_index").size()
        for e, length in zip(eps["episode_index"], eps["length"]):
            if counts.get(e, 0) != length:
                problems.append(f"{path}: episode {e} has {counts.get(e, 0)} rows, meta/episodes says {length}")
    for key in videos:
        h, w = info["features"][key]["shape"][:2]
        for (chunk, file), eps in episodes.groupby([f"videos/{key}/chunk_index", f"videos/{key}/file_index"]):
            path = root / info["video_path"].format(video_key=key, chunk_index=chunk, file_index=file)
            want = int(round(eps[f"videos/{key}/to_timestamp"].max() * info["fps"]))
            got, shape, error = decode_all(path)
            if error or got != want or shape not in (None, (h, w)):
                what = error or (f"{got} frames decodable, the episodes need {want}" if got != want
                                 else f"frames are {shape}, info.json says {(h, w)}")
                problems.append(f"{path}: {what}")
    return {"episodes": info["total_episodes"], "frames": info["total_frames"], "lengths": episodes["length"].tolist(),
            "actions": load_actions(root, info, episodes) if "action" in values else None}


def decode_all(path: Path) -> tuple[int, tuple | None, str | None]:
    import av

    if not path.is_file():
        return 0, None, "missing"
    frames, shape = 0, None
    try:
        with av.open(str(path)) as container:
            for frame in container.decode(video=0):
                frames, shape = frames + 1, (frame.height, frame.width)
    except (av.FFmpegError, OSError, ValueError) as e:
        return frames, shape, f"not decodable after {frames} frames ({e})"
    return frames, shape, None


def load_actions(root: Path, info: dict, episodes) -> dict[int, np.ndarray]:
    import pandas as pd

    out = {}
    for (chunk, file), _ in episodes.groupby(["data/chunk_index", "data/file_index"]):
        try:
            data = pd.read_parquet(root / info["data_path"].format(chunk_index=chunk, file_index=file))
        except (OSError, ValueError):
            continue  # already reported
        for e, rows in data.groupby("episode_index"):
            out[int(e)] = np.stack(rows.sort_values("frame_index")["action"].to_numpy())
    return out


def check_particles(root: Path, grip: dict, problems: list[str]) -> int:
    try:
        n_particles = json.loads((root / SIM_META).read_text())["export"]["sim"]["n_particles"]
    except (OSError, ValueError, KeyError) as e:
        problems.append(f"{root / SIM_META}: unreadable ({e})")
        return 0
    for e, length in enumerate(grip.get("lengths", [])):
        path = episode_file(root / "particles", e)
        try:
            with np.load(path) as z:
                arrays = {k: z[k] for k in z.files}  # reads every member: a truncated file fails here
        except Exception as err:  # noqa: BLE001 - zipfile, OSError, ValueError: all "unreadable"
            problems.append(f"{path}: {'missing' if not path.exists() else f'unreadable ({type(err).__name__}: {err})'}")
            continue
        want = {"positions": ((length, n_particles, 3), np.float32), "actions": ((length - 1, 4), np.float32)}
        for key, (shape, dtype) in want.items():
            a = arrays.get(key)
            if a is None or a.shape != shape or a.dtype != dtype:
                got = "absent" if a is None else f"{a.dtype} {a.shape}"
                problems.append(f"{path}: {key} is {got}, expected {np.dtype(dtype)} {shape}")
        if "positions" in arrays and not np.isfinite(arrays["positions"]).all():
            problems.append(f"{path}: positions are not all finite")
        actions = (grip.get("actions") or {}).get(e)
        if actions is not None and "actions" in arrays and arrays["actions"].shape == actions[:-1].shape \
                and not np.allclose(arrays["actions"], actions[:-1]):
            problems.append(f"{path}: actions differ from the dataset's (episode {e})")
    return len(grip.get("lengths", []))


def verify(root: Path) -> tuple[list[str], list[str]]:
    """(summary lines, problems) for the export at root."""
    problems: list[str] = []
    if not (root / "meta" / "info.json").is_file():
        return [], [f"{root}: no LeRobot dataset here (no meta/info.json)"]
    grip = check_dataset(root, problems)
    n_particles = check_particles(root, grip, problems)
    lines = [f"grip-level dataset   {root}: {grip.get('episodes')} episodes, {grip.get('frames')} frames, "
             f"{n_particles} particle files"]
    frames_root = root.with_name(root.name + "_frames")
    if frames_root.exists():
        frames = check_dataset(frames_root, problems)
        if frames and grip and frames["episodes"] != grip["episodes"]:
            problems.append(f"{frames_root}: {frames['episodes']} episodes, the grip-level dataset has {grip['episodes']}")
        lines.append(f"control-rate dataset {frames_root}: {frames.get('episodes')} episodes, {frames.get('frames')} frames")
    return lines, problems


def verify_cli(argv: list[str]) -> None:
    roots = [a.split("=", 1)[1] for a in argv if a.startswith("--verify=")] + [a for a in argv if not a.startswith("--")]
    if len(roots) != 1:
        raise ValueError("usage: deform-export --verify ROOT (the grip-level dataset folder)")
    lines, problems = verify(Path(roots[0]))
    for line in lines:
        print(line)
    for p in problems:
        print(f"  problem: {p}")
    if problems:
        raise SystemExit(f"deform-export: verify: {len(problems)} problem(s) in {roots[0]}")
    print("verify: every file opened and matches meta/info.json")
