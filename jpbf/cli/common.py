"""What every command shares: exit codes, the one-line usage error, --set parsing,
outputs checked before anything runs, the compilation cache's place."""

from __future__ import annotations

import argparse
import os

EXIT_BAD_INPUT = 2


EXIT_FAILED = 1


EXIT_INTERRUPTED = 130


class UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, not argparse's usage block
        raise UsageError(message)


def _set_values(items, option: str = "--set") -> dict:
    """Scene overrides from KEY=VALUE strings (values are TOML), the one parser of them."""
    from jpbf.scene import parse_value

    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise UsageError(f"{option} expects KEY=VALUE, got '{item}'")
        out[key.strip()] = parse_value(value.strip())
    return out


def _overrides(args) -> dict:
    """A command's scene overrides: --preset, then --set, then --steps or --duration."""
    out = {}
    if getattr(args, "preset", None):
        from jpbf.scene.presets import preset_overrides

        out.update(preset_overrides(args.preset))
    out.update(_set_values(args.set))
    if args.steps is not None:
        out["steps"] = args.steps
    if args.duration is not None:
        out["duration"] = args.duration
    return out


def _pair(text: str | None, option: str, meaning: str, sep=",", kind=float, shown=None):
    """Two numbers from `text` ('A,B'), or one error line naming `option` and what was
    given (`shown`, default `text`)."""
    if text is None:
        return None
    try:
        pair = tuple(kind(v) for v in text.lower().split(sep))
    except ValueError:
        pair = ()
    if len(pair) != 2:
        raise UsageError(f"{option} expects {meaning}, got '{text if shown is None else shown}'")
    return pair


def writable_output(path, force: bool, suffix: str | None = None):
    """`path` as a Path, once it is sure the command may write it: not a directory, the right
    suffix, not overwritten without --force, and its directory made and writable."""
    import os
    from pathlib import Path

    path = Path(path)
    if path.is_dir():
        raise UsageError(f"'{path}' is a directory; name a file")
    if suffix and path.suffix.lower() != suffix:
        raise UsageError(f"'{path}' must end in {suffix}")
    if path.exists() and not force:
        raise FileExistsError(f"'{path}' exists; pass --force to overwrite it")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise UsageError(f"cannot make the directory of '{path}': {err.strerror or err}") from None
    if not os.access(path.parent, os.W_OK):
        raise UsageError(f"cannot write to '{path.parent}': permission denied")
    return path


def compilation_cache_dir() -> str | None:
    """Where the command keeps XLA's compiled programs, or None where the cache is off."""
    where = os.environ.get("JPBF_CACHE_DIR")
    if where is None:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        where = os.path.join(base, "jpbf", "xla")
    return None if where in ("", "off") else where
