"""`jpbf scenes`: list the built-in scenes, or print one."""

from __future__ import annotations

from jpbf.cli.common import (
    UsageError,
)


def add_parser(sub) -> None:
    scenes = sub.add_parser("scenes", help="list built-in scenes, or `show NAME` to print one")
    scenes.add_argument("action", nargs="?", choices=("show",))
    scenes.add_argument("name", nargs="?")


def cmd_scenes(args) -> int:
    from jpbf import scene as scene_mod

    if args.action == "show":
        if not args.name:
            raise UsageError("scenes show needs a NAME")
        print(scene_mod.builtin_text(args.name), end="")
        return 0
    if args.name:
        raise UsageError(
            f"unexpected argument '{args.name}'; did you mean `jpbf scenes show {args.name}`?"
        )
    names = scene_mod.builtin_names()
    width = max(len(name) for name in names)
    for name in names:
        print(f"{name:{width}s}  {_scene_summary(scene_mod.builtin_text(name))}")
    return 0


def _scene_summary(text: str) -> str:
    """A built-in scene's first sentence: its leading comment block, lines joined."""
    lines = []
    for line in text.splitlines():
        if not line.startswith("#"):
            break
        lines.append(line.lstrip("#").strip())
    words = " ".join(lines)
    end = words.find(". ")
    return words if end < 0 else words[: end + 1]
