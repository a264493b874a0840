"""Files the policy reads, checked before the work so a broken one is named, not met deep inside
LeRobot (a missing parquet or video otherwise surfaces as a Hub "OfflineModeIsEnabled" error, a
truncated video as "no more frames left to decode", a truncated model.safetensors as a
deserialising error). The full check of an export is `deform-export --verify ROOT`."""

from __future__ import annotations

import json
import struct
from pathlib import Path


def check_safetensors(path: Path) -> dict:
    """The header parses and the file is as long as the tensors it declares; returns the header."""
    path = Path(path)
    size = path.stat().st_size
    try:
        with open(path, "rb") as f:
            (n,) = struct.unpack("<Q", f.read(8))
            if n > size - 8:
                raise ValueError(f"header of {n} bytes")
            header = json.loads(f.read(n))
        end = max((t["data_offsets"][1] for k, t in header.items() if k != "__metadata__"), default=0)
    except (struct.error, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{path}: not a readable safetensors file ({e}); the file is corrupt or truncated: "
                         "copy it again or retrain") from None
    if size < 8 + n + end:
        raise ValueError(f"{path}: truncated: {size} bytes, its header declares {8 + n + end}; copy it again or retrain")
    return header


def saved_tensor_names(path: Path) -> list[str] | None:
    """The tensor names in a safetensors file's header (None: no such local file)."""
    path = Path(path)
    if not path.is_file():
        return None
    return [k for k in check_safetensors(path) if k != "__metadata__"]


def check_dataset_files(root: Path, episodes: list[int] | None = None) -> None:
    """Every data parquet and video the episodes need exists, opens, and holds their frames."""
    import av
    import pandas as pd
    import pyarrow.parquet as pq

    root = Path(root)
    info = json.loads((root / "meta" / "info.json").read_text())
    meta = pd.concat([pd.read_parquet(p) for p in sorted((root / "meta" / "episodes").glob("*/*.parquet"))])
    if episodes is not None:
        meta = meta[meta["episode_index"].isin(episodes)]
    for (chunk, file), eps in meta.groupby(["data/chunk_index", "data/file_index"]):
        path = root / info["data_path"].format(chunk_index=chunk, file_index=file)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: missing (episodes {eps['episode_index'].tolist()} of --dataset.root={root} "
                                    "are in it); re-export the dataset or restore the file")
        try:
            rows = pq.ParquetFile(path).metadata.num_rows
        except Exception as e:  # noqa: BLE001 - pyarrow raises several types for a damaged file
            raise ValueError(f"{path}: not a readable parquet file ({e})") from None
        if rows < int(eps["dataset_to_index"].max() - eps["dataset_from_index"].min()):
            raise ValueError(f"{path}: {rows} rows, fewer than its episodes' frames")
    for key in [k for k, f in info["features"].items() if f["dtype"] == "video"]:
        for (chunk, file), eps in meta.groupby([f"videos/{key}/chunk_index", f"videos/{key}/file_index"]):
            path = root / info["video_path"].format(video_key=key, chunk_index=chunk, file_index=file)
            if not path.is_file():
                raise FileNotFoundError(f"{path}: missing (video of episodes {eps['episode_index'].tolist()}); "
                                        "re-export the dataset or restore the file")
            need = int(round(eps[f"videos/{key}/to_timestamp"].max() * info["fps"]))
            try:
                with av.open(str(path)) as container:  # demuxing only: cheap, and a truncated file runs short
                    packets = sum(1 for p in container.demux(video=0) if p.size)
            except (av.FFmpegError, OSError) as e:
                raise ValueError(f"{path}: not a readable video ({e}); re-export the dataset") from None
            if packets < need:
                raise ValueError(f"{path}: truncated: {packets} frames, its episodes need {need}; re-export the dataset")
