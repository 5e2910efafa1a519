"""A user's robot description file, as ``identify`` and ``ir-calibrate`` write it.

The tools edit the TOML table of a description (:func:`onboard.robot.description.description_data`)
and write it back into the text of the description they edited, with tomlkit: only the values
that changed are replaced, so the user's comments, order and alignment stay. Should that text not
read back as the edited table (a layout tomlkit cannot update in place), :func:`dumps` writes
the table plainly instead, without the comments, and the header says so. A file is validated
with onboard's own parser before it is written, and written atomically, so a crash or a bad edit
never leaves a broken description behind. The written file starts with a header (comment lines
beginning ``# firmware-tools:``) saying which tool wrote it from what; a later write replaces it.

Where it goes (:func:`target_path`): ``--out`` if given; else the user's own ``--robot`` file,
updated in place; else, for a shipped robot, a copy in the current directory
(``./king_spider.toml``). The packaged files are never written, and an existing file is replaced
only when it is the description being edited.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import re
import tempfile
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

import tomlkit

from firmware_tools.link import UsageError
from onboard.robot import description as D

PACKAGE_DIR = Path(D.__file__).resolve().parent
_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")


def read_data(robot: str) -> tuple[dict[str, Any], str]:
    """The editable TOML table of ``--robot`` (a shipped name or a path) and its source label."""
    try:
        data, source = D.description_data(robot)
        D.parse_description(data, source)  # refuse to edit a description that is already invalid
    except D.DescriptionError as exc:
        raise UsageError(str(exc)) from None
    return data, source


def _key(key: str) -> str:
    return key if _BARE_KEY.fullmatch(key) else _value(key, "key")


def _value(value: Any, where: str) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise UsageError(f"{where} = {value}: a description holds finite numbers only")
        return repr(float(value))  # the shortest text that reads back as the same float (numpy's too)
    if isinstance(value, str):
        # JSON's escapes are valid in TOML basic strings; TOML also wants DEL escaped, JSON does not
        return json.dumps(value, ensure_ascii=False).replace("\x7f", "\\u007f")
    if isinstance(value, list):
        return "[" + ", ".join(_value(v, f"{where}[{i}]") for i, v in enumerate(value)) + "]"
    if isinstance(value, dict):
        if not value:
            return "{}"
        return "{ " + ", ".join(f"{_key(k)} = {_value(v, f'{where}.{k}')}" for k, v in value.items()) + " }"
    raise UsageError(f"{where}: cannot write a {type(value).__name__} value to a robot description")


def dumps(data: dict[str, Any], header: tuple[str, ...] = ()) -> str:
    """TOML text that ``tomllib.loads`` reads back as ``data``: top-level values first (an array
    of tables one inline table a line, like the shipped ``servos``), then each table as a
    ``[section]``. ``header`` lines become leading comments."""
    lines = [f"# {line}" for line in header]
    sections = {k: v for k, v in data.items() if isinstance(v, dict)}
    for key, value in data.items():
        if key in sections:
            continue
        if isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
            lines.append(f"{_key(key)} = [")
            lines += [f"  {_value(v, f'{key}[{i}]')}," for i, v in enumerate(value)]
            lines.append("]")
        else:
            lines.append(f"{_key(key)} = {_value(value, key)}")
    for key, table in sections.items():
        lines += ["", f"[{_key(key)}]"]
        lines += [f"{_key(k)} = {_value(v, f'{key}.{k}')}" for k, v in table.items()]
    return "\n".join(lines) + "\n"


def target_path(robot: str, out: str | None) -> Path:
    """Where the edited description goes (see the module docstring); UsageError if that would
    overwrite a packaged description or a different file."""
    editing_a_file = robot not in D.SHIPPED
    if out is not None:
        path = Path(out)
    elif editing_a_file:
        path = Path(robot)
    else:
        path = Path(D.SHIPPED[robot])
    if path.resolve().parent == PACKAGE_DIR:
        raise UsageError(f"{path} is a packaged description, which is never overwritten; pass --out my_robot.toml "
                         "and load that with `onboard run --robot my_robot.toml`")
    if not path.resolve().parent.is_dir():
        raise UsageError(f"{path}: the directory {path.resolve().parent} does not exist; create it or choose "
                         "another --out")
    if path.exists() and not (editing_a_file and path.resolve() == Path(robot).resolve()):
        raise UsageError(f"{path} exists and is not the description being edited (--robot {robot}); pass "
                         f"--robot {path} to update it, or choose another --out")
    return path


HEADER_MARK = "firmware-tools: "


def _original_text(robot: str) -> str:
    if robot in D.SHIPPED:
        return resources.files("onboard.robot").joinpath(D.SHIPPED[robot]).read_text(encoding="utf-8")
    return Path(robot).read_text(encoding="utf-8")


def _update(container, data: dict[str, Any]) -> None:
    """Set in the tomlkit ``container`` what differs from ``data``, in place: an array of tables
    of the same length entry by entry, so the comments between its lines stay."""
    for key in [k for k in container if k not in data]:
        del container[key]
    for key, value in data.items():
        old = container.get(key)
        if isinstance(value, dict) and isinstance(old, dict):
            _update(old, value)
        elif (isinstance(value, list) and isinstance(old, list) and len(old) == len(value)
              and all(isinstance(v, dict) and isinstance(o, dict) for v, o in zip(value, old))):
            for entry, new in zip(old, value):
                _update(entry, new)
        elif key not in container or _plain(old) != value:
            container[key] = value


def _plain(item: Any) -> Any:
    return item.unwrap() if hasattr(item, "unwrap") else item


def edit_text(original: str, data: dict[str, Any], header: tuple[str, ...]) -> str | None:
    """``original`` with ``data``'s values and ``header`` put in, its comments kept; None when the
    result would not read back as ``data``."""
    kept = "".join(line for line in original.splitlines(keepends=True)
                   if not line.startswith(f"# {HEADER_MARK}"))
    try:
        document = tomlkit.parse(kept)
    except tomlkit.exceptions.ParseError:
        return None
    _update(document, data)
    text = "".join(f"# {HEADER_MARK}{line}\n" for line in header) + tomlkit.dumps(document)
    try:
        return text if tomllib.loads(text) == data else None
    except tomllib.TOMLDecodeError:
        return None


def save(data: dict[str, Any], path: Path, header: tuple[str, ...], edited: str | None = None) -> D.RobotDescription:
    """Validate ``data`` as a description, then write it to ``path`` atomically: into the text of
    the description ``edited`` (the ``--robot`` given) with its comments kept, when there is one."""
    try:
        robot = D.parse_description(data, str(path))
    except D.DescriptionError as exc:
        raise UsageError(f"not written: the edited description would be invalid: {exc}") from None
    text = edit_text(_original_text(edited), data, header) if edited is not None else None
    if text is None:
        text = dumps(data, [f"{HEADER_MARK}{line}" for line in header]
                     + [f"{HEADER_MARK}the original's comments could not be kept"] * (edited is not None))
    directory = path.resolve().parent
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=directory)
    try:
        os.chmod(tmp, path.stat().st_mode & 0o777 if path.exists() else 0o644)  # mkstemp makes it 0600
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise
    return robot


def add_command(sub, parent: argparse.ArgumentParser, name: str, *, summary: str, doc: str, examples: tuple[str, ...],
                robot_help: str) -> argparse.ArgumentParser:
    """The subparser of a command that edits a description: its help is the module docstring
    ``doc`` (less the title and the reST markup) and ``examples``; it has ``--robot`` and ``--out``."""
    text = re.sub(r"``|\*\*|\*", "", doc.split("\n", 2)[2])
    p = sub.add_parser(name, parents=[parent], help=summary, formatter_class=argparse.RawDescriptionHelpFormatter,
                       description=text + "\nExamples:\n" + "".join(f"  {e}\n" for e in examples))
    p.add_argument("--robot", default="king-spider",
                   help=f"king-spider, dinosaur or a description .toml{robot_help} (default king-spider)")
    p.add_argument("--out", help="description file to write (default: --robot itself if it is your file, else a "
                                 "copy in the current directory, e.g. ./king_spider.toml; never a packaged one)")
    return p
