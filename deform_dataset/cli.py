"""How deform-export ends: a user error is one line naming the flag, file or value; a traceback
only for a bug (or with --debug=true / DEFORM_DEBUG=1); Ctrl-C says how to resume.

policies/cli.py is the same contract for deform-train and deform-eval (with choice-typed
groups like --policy.type); this package keeps its own because it may not import policies.
"""

from __future__ import annotations

import dataclasses
import difflib
import os
import sys
import typing

import draccus
from draccus.utils import ParsingError

# The commands' terminal shows their own lines: no Taichi version banner when deform_dataset.sim
# imports taichi (this module is imported first, by export.py), nor in the workers (inherited).
os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "false")
USER_ERRORS = (ValueError, OSError, RuntimeError, ParsingError)  # RuntimeError: SimulationError, no CUDA


def dotted_fields(cls, prefix: str = "") -> dict[str, bool]:
    """Every flag of a nested dataclass config -> True for a group (e.g. `episode`)."""
    out = {}
    for f in dataclasses.fields(cls):
        tp = typing.get_type_hints(cls)[f.name]
        out[prefix + f.name] = dataclasses.is_dataclass(tp)
        if dataclasses.is_dataclass(tp):
            out |= dotted_fields(tp, f"{prefix}{f.name}.")
    return out


def parse(config_class, argv: list[str]):
    """draccus.parse, but an unknown flag, or a group given a value, is one line with a suggestion."""
    fields = dotted_fields(config_class)
    values = [k for k, group in fields.items() if not group]
    for tok in argv:
        name = tok[2:].split("=", 1)[0]
        if not tok.startswith("--") or name in values or tok in ("--help", "-h"):
            continue
        guess = difflib.get_close_matches(name, values, n=1)
        hint = f"; did you mean --{guess[0]}?" if guess else ""
        what = "is a group of flags, not a value" if fields.get(name) else "is an unknown flag"
        raise ValueError(f"--{name} {what}{hint}")
    return draccus.parse(config_class=config_class, args=argv)


def user_message(e: BaseException) -> str | None:
    """The message a user can act on (draccus's "Couldn't instantiate class" hides it), None for a bug."""
    while isinstance(e, ParsingError) and e.__cause__ is not None and str(e).startswith("Couldn't instantiate"):
        e = e.__cause__
    if not isinstance(e, USER_ERRORS):
        return None
    msg = str(e).splitlines()[0] if str(e) else type(e).__name__
    return "--" + msg[1:].replace("`", "", 1) if isinstance(e, ParsingError) and msg.startswith("`") else msg


def run_main(prog: str, fn, argv: list[str]) -> None:
    debug = os.environ.get("DEFORM_DEBUG", "") not in ("", "0", "false")
    if any(a in ("--debug", "--debug=true") for a in argv):
        debug = True
    argv = [a for a in argv if a != "--debug" and not a.startswith("--debug=")]
    try:
        fn(argv)
    except KeyboardInterrupt:
        if debug:
            raise
        print(f"\n{prog}: interrupted; re-run the same command to resume", file=sys.stderr)
        raise SystemExit(130) from None
    except Exception as e:
        msg = None if debug else user_message(e)
        if msg is None:
            raise
        raise SystemExit(f"{prog}: error: {msg}") from None
