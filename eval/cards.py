"""Put the evaluation table into a checkpoint's model card without touching the rest of it."""

from __future__ import annotations

import os
import re
import tempfile
from pathlib import Path

BEGIN, END = "<!-- deform-eval:begin -->", "<!-- deform-eval:end -->"
PLACEHOLDER = "{{evaluation}}"


def default_mode(directory: bool = False) -> int:
    """The permissions a plain open()/mkdir() would give (mkstemp/mkdtemp use 0600/0700)."""
    umask = os.umask(0)
    os.umask(umask)
    return (0o777 if directory else 0o666) & ~umask


def atomic_write_text(path: Path, text: str) -> None:
    """Write to a temp file in the same folder, then rename: readers never see half a file."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.chmod(tmp, default_mode())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def insert_evaluation(card_text: str, section_body: str) -> str:
    """Returns the card with its evaluation section set to `section_body`.

    Order of preference: the block between our markers (a re-run replaces it); the template's
    `{{evaluation}}` placeholder; the body of an existing `## Evaluation` heading (up to the
    next `## ` heading); else a new `## Evaluation` section appended at the end."""
    block = f"{BEGIN}\n{section_body.strip()}\n{END}"
    if BEGIN in card_text and END in card_text:
        start, stop = card_text.index(BEGIN), card_text.index(END) + len(END)
        return card_text[:start] + block + card_text[stop:]
    if PLACEHOLDER in card_text:
        return card_text.replace(PLACEHOLDER, block, 1)
    m = re.search(r"^## Evaluation[^\n]*\n", card_text, flags=re.M)
    if m:
        nxt = re.search(r"^## ", card_text[m.end():], flags=re.M)
        stop = m.end() + nxt.start() if nxt else len(card_text)
        return card_text[: m.end()] + "\n" + block + "\n\n" + card_text[stop:].lstrip("\n")
    return card_text.rstrip("\n") + "\n\n## Evaluation\n\n" + block + "\n"


def update_model_card(pretrained_dir: Path, section_body: str) -> Path:
    path = Path(pretrained_dir) / "README.md"
    text = path.read_text() if path.is_file() else "# deform_wm\n"
    atomic_write_text(path, insert_evaluation(text, section_body))
    return path
