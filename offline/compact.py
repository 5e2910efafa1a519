"""``offline compact``: run logs cut down to what learning curves need, small enough for git.

    results = compact_logs(["logs/5dof-grid-crawl-dcob-seed0-....msgpack"], Path("notebooks/data/fig8/5dof-grid-crawl"))

A compact log is a run log (onboard.formats) with the same file name as its source, holding
the source's header unchanged and, in their order, its records of the types in
:data:`KEPT_RECORDS`:

* ``episode``: the learning curve;
* ``resume``: where a run was continued; ``offline.logs`` counts an episode that a resume
  re-ran once, by these markers, so they must stay where they were;
* ``fault``: why a robot run stopped (small, and the curve's gap is explained by it).

Action records and checkpoints (the bulk: a 5dof-grid DCOB learner is 1.5 MB per checkpoint)
are dropped. A last record ``{"type": "compacted", "source": file name, "source_sha256",
"source_bytes", "source_complete", "dropped": {record type: count}}`` says what the file was
made from; readers skip record types they do not know. A compact log has no checkpoint, so
it cannot be resumed or evaluated: keep the source for that.
"""
from __future__ import annotations

import os
import secrets
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from onboard.formats import LogWriter, file_digest, read_log

__all__ = ["KEPT_RECORDS", "CompactResult", "compact_log", "compact_logs"]

KEPT_RECORDS = ("episode", "resume", "fault")
_FORMAT_KEYS = ("type", "format", "version")  # written by LogWriter itself


@dataclass(frozen=True)
class CompactResult:
    source: Path
    target: Path
    kept: int  # records after the header, the "compacted" one not counted
    dropped: dict[str, int]
    source_bytes: int
    target_bytes: int
    problem: str | None  # the source was cut off here; its complete records were compacted


def compact_log(source: Path, target: Path) -> CompactResult:
    """Write the compact form of ``source`` to ``target`` (replaced atomically if it exists)."""
    contents = read_log(source)  # FormatError naming the file for anything that is not a run log
    kept = [r for r in contents.records if r["type"] in KEPT_RECORDS]
    dropped = dict(Counter(r["type"] for r in contents.records if r["type"] not in KEPT_RECORDS))
    header = {k: v for k, v in contents.header.items() if k not in _FORMAT_KEYS}
    size = source.stat().st_size
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.name}.{secrets.token_hex(4)}.tmp")
    try:
        with LogWriter(tmp, header) as log:
            for record in kept:
                log.write(record["type"], **{k: v for k, v in record.items() if k != "type"})
            log.write("compacted", source=source.name, source_sha256=file_digest(source), source_bytes=size,
                      source_complete=contents.complete, dropped=dropped)
            log.sync()
        os.replace(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)
    return CompactResult(source, target, len(kept), dropped, size, target.stat().st_size, contents.problem)


def compact_logs(sources: list[Path], out_dir: Path) -> list[CompactResult]:
    """Compact every log into ``out_dir`` under its own name. ValueError, before anything is
    written, for a target that is one of the sources or two sources of the same name."""
    targets: dict[str, Path] = {}
    for source in sources:
        target = out_dir / source.name
        if target.exists() and any(target.samefile(s) for s in sources):
            raise ValueError(f"--out {out_dir}: {target} is an input log and would be overwritten; "
                             "pass another folder")
        if source.name in targets:
            raise ValueError(f"{source} and {targets[source.name]} have the same name and would be written to "
                             f"the same {target}; compact them into separate folders")
        targets[source.name] = source
    return [compact_log(source, out_dir / source.name) for source in sources]
