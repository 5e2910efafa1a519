"""``offline compact``: run logs cut down to what learning curves need, small enough for git.

    results = compact_logs(["logs/5dof-grid-crawl-dcob-seed0-....msgpack"], Path("notebooks/data/fig8/5dof-grid-crawl"))

A compact log is a run log (onboard.formats) with the same file name as its source, holding
the source's header and, in their order, its records of the types in :data:`KEPT_RECORDS`:

* ``episode``: the learning curve;
* ``resume``: where a run was continued; ``offline.logs`` counts an episode that a resume
  re-ran once, by these markers, so they must stay where they were;
* ``fault``: why a robot run stopped (small, and the curve's gap is explained by it).

Action records and checkpoints (the bulk: a 5dof-grid DCOB learner is 1.5 MB per checkpoint)
are dropped. A last record ``{"type": "compacted", "source": file name, "source_sha256",
"source_bytes", "source_complete", "dropped": {record type: count}}`` says what the file was
made from; readers skip record types they do not know. A compact log has no checkpoint, so
it cannot be resumed or evaluated: keep the source for that.

The header is the source's, but for a large BF set (more than :data:`SHARED_BFSET_BYTES` of
arrays: 5-DoF-Dyn's 215 units with full 21 × 21 covariances are 0.8 MB, six times a whole
learning curve). Every run of a condition carries the same one, so it is written once, as a
BF-set file ``bfset-<digest>.bfset`` beside the logs (usable with ``--bf``), and the header's
``bfset`` becomes ``{"file": that name, "digest": its digest}``. :func:`with_bfset` puts the
set back; ``offline.logs`` does so as it reads, so a header reads as its source's.
"""
from __future__ import annotations

import os
import secrets
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from onboard import formats
from onboard.bfset import BFSET_FORMAT, BFSET_VERSION, BFSet
from onboard.formats import LogWriter, file_digest, read_log

__all__ = ["KEPT_RECORDS", "SHARED_BFSET_BYTES", "CompactResult", "compact_log", "compact_logs", "with_bfset"]

KEPT_RECORDS = ("episode", "resume", "fault")
SHARED_BFSET_BYTES = 64 * 1024  # a header's BF set with more array bytes than this is written once per folder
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
    shared_bfset: Path | None = None  # the BF-set file beside the logs that the header refers to


def compact_log(source: Path, target: Path) -> CompactResult:
    """Write the compact form of ``source`` to ``target`` (replaced atomically if it exists)."""
    contents = read_log(source)  # FormatError naming the file for anything that is not a run log
    kept = [r for r in contents.records if r["type"] in KEPT_RECORDS]
    dropped = dict(Counter(r["type"] for r in contents.records if r["type"] not in KEPT_RECORDS))
    header = {k: v for k, v in contents.header.items() if k not in _FORMAT_KEYS}
    size = source.stat().st_size
    target.parent.mkdir(parents=True, exist_ok=True)
    header, shared = _share_bfset(header, target.parent)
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
    return CompactResult(source, target, len(kept), dropped, size, target.stat().st_size, contents.problem, shared)


def _share_bfset(header: dict, folder: Path) -> tuple[dict, Path | None]:
    """``header`` with a large BF set replaced by a reference to its file in ``folder`` (written
    there unless a file of that name is there already: the name is the set's digest), and that
    file; a header with a small BF set, or none, as it is."""
    payload = header.get("bfset")
    if not isinstance(payload, dict) or "cov" not in payload:
        return header, None
    if sum(np.asarray(payload[k]).nbytes for k in ("centers", "cov")) <= SHARED_BFSET_BYTES:
        return header, None
    digest = BFSet.from_payload(payload, "the log's BF set").digest
    name = f"bfset-{digest[:16]}.bfset"
    path = folder / name
    if not path.exists():
        tmp = path.with_name(f".{name}.{secrets.token_hex(4)}.tmp")
        try:
            formats.write_document(tmp, BFSET_FORMAT, BFSET_VERSION, payload)
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)
    return {**header, "bfset": {"file": name, "digest": digest}}, path  # the key keeps its place


def with_bfset(header: dict, log_path: Path) -> dict:
    """``header`` of the log at ``log_path`` with its BF set in place when a compact log's header
    refers to a BF-set file beside it. ValueError when that file is missing or holds another set."""
    reference = header.get("bfset")
    if not (isinstance(reference, dict) and set(reference) == {"file", "digest"}):
        return header
    path = Path(log_path).parent / str(reference["file"])
    try:
        _, payload = formats.read_document(path, BFSET_FORMAT, (BFSET_VERSION,))
    except (OSError, formats.FormatError) as exc:
        raise ValueError(f"{log_path}: its BF set is in {path.name}, which cannot be read ({exc}); keep the "
                         ".bfset file beside the compact logs") from None
    if BFSet.from_payload(payload, str(path)).digest != reference["digest"]:
        raise ValueError(f"{log_path}: {path} holds another BF set than the log's (digest "
                         f"{reference['digest'][:16]}…); compact the run again")
    return {**header, "bfset": payload}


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
