"""How deform-train and deform-eval end: a user error is one line naming the flag, file or value;
a traceback only for a bug (or with --debug=true / DEFORM_DEBUG=1); Ctrl-C says how to resume.

deform_dataset has its own small copy (deform_dataset/cli.py): it may not import policies.
"""

from __future__ import annotations

import dataclasses
import difflib
import os
import sys
import types
import typing
from typing import Callable

import draccus
from draccus.utils import ParsingError

USER_ERRORS: tuple[type[BaseException], ...] = (ValueError, OSError, ParsingError)
INTERRUPTED = "interrupted; re-run the same command to resume"


def flag_names(cls, argv: list[str], prefix: str = "") -> dict[str, bool] | None:
    """Dotted flags of a draccus config -> True for a group of flags (a nested config).
    A choice-typed group (`--policy.type=...`) uses the class its `.type` flag picks; None
    where the names cannot be known (an unresolvable annotation, a choice with no type)."""
    try:
        hints = typing.get_type_hints(cls)
    except Exception:  # noqa: BLE001 - an annotation we cannot resolve: do not guess
        return None
    out: dict[str, bool] = {}
    for f in dataclasses.fields(cls):
        name, tp = prefix + f.name, hints.get(f.name)
        args = [a for a in typing.get_args(tp) if a is not type(None)] if _is_union(tp) else [tp]
        sub = args[0] if len(args) == 1 and isinstance(args[0], type) and dataclasses.is_dataclass(args[0]) else None
        out[name] = sub is not None
        if sub is None:
            continue
        if hasattr(sub, "get_choice_class"):
            out[f"{name}.type"] = out[f"{name}.path"] = out[f"{name}.discover_packages_path"] = False
            chosen = _flag_value(argv, f"{name}.type")
            try:
                sub = sub.get_choice_class(chosen) if chosen else None
            except Exception:  # noqa: BLE001 - an unknown type: draccus names it itself
                sub = None
        nested = flag_names(sub, argv, name + ".") if sub is not None else None
        if nested is None:
            out[name + ".*"] = False  # anything below it is accepted
        else:
            out |= nested
    return out


def _is_union(tp) -> bool:
    return typing.get_origin(tp) in (typing.Union, types.UnionType)


def _flag_value(argv: list[str], name: str) -> str | None:
    for tok in reversed(argv):
        if tok.startswith(f"--{name}="):
            return tok.split("=", 1)[1]
    return None


def check_flags(argv: list[str], known: dict[str, bool] | None, extra: tuple[str, ...] = ()) -> None:
    """An unknown flag, or a group given a value (`--episode=2`), is a one-line error with a suggestion."""
    if known is None:
        return
    values = [k for k, group in known.items() if not group and not k.endswith(".*")] + list(extra)
    wildcards = [k[:-1] for k in known if k.endswith(".*")]
    for tok in argv:
        if not tok.startswith("--") or tok in ("--help", "-h"):
            continue
        name = tok[2:].split("=", 1)[0]
        if name in values or any(name.startswith(w) for w in wildcards):
            continue
        guess = difflib.get_close_matches(name, values, n=1)
        hint = f"; did you mean --{guess[0]}?" if guess else ""
        what = "is a group of flags, not a value" if known.get(name) else "is an unknown flag"
        raise ValueError(f"--{name} {what}{hint}")


def parse(config_class, argv: list[str]):
    """draccus.parse after check_flags."""
    check_flags(argv, flag_names(config_class, argv))
    return draccus.parse(config_class=config_class, args=argv)


def user_message(e: BaseException, user_errors=USER_ERRORS) -> str | None:
    """The project's own message behind an error, or None for a bug. draccus wraps a config's
    ValueError as "Couldn't instantiate class ...": the wrapped message is the one that says what is wrong."""
    while isinstance(e, ParsingError) and str(e).startswith("Couldn't instantiate") and e.__cause__ is not None:
        e = e.__cause__
    if not isinstance(e, user_errors):
        return None
    msg = str(e)
    if isinstance(e, ParsingError) and msg.startswith("`"):  # "`sim.n_particles`: Couldn't parse ..."
        msg = "--" + msg[1:].replace("`", "", 1)
    if isinstance(e, OSError) and e.filename and str(e.filename) not in msg:
        msg = f"{e.filename}: {msg}"
    return msg.splitlines()[0] if msg else type(e).__name__


def run_main(prog: str, fn: Callable[[list[str]], object], argv: list[str] | None = None,
             user_errors=USER_ERRORS, interrupted: str = INTERRUPTED) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = os.environ.get("DEFORM_DEBUG", "") not in ("", "0", "false")
    for tok in [t for t in argv if t == "--debug" or t.startswith("--debug=")]:
        argv.remove(tok)
        debug = tok.split("=", 1)[-1].lower() not in ("false", "0") if "=" in tok else True
    try:
        fn(argv)
    except KeyboardInterrupt:
        if debug:
            raise
        print(f"\n{prog}: {interrupted}", file=sys.stderr)
        raise SystemExit(130) from None
    except Exception as e:
        msg = None if debug else user_message(e, user_errors)
        if msg is None:
            raise
        raise SystemExit(f"{prog}: error: {msg}") from None
