"""A learnt agent taken out of a run log or an agent file, checked, and what its greedy
evaluation episodes amount to (``onboard eval``, ``sim eval``, ``onboard export``, ``--agent``).

    learnt = load_learnt(Path("logs/king-spider-dcob-seed0-....msgpack"), episode=40)
    learnt.agent            # the learner as checkpointed after 40 episodes
    learnt.provenance()     # {"source", "source_sha256", "episode", "body"}: what a derived log's header names

Checkpoints are the ``checkpoint`` records {episode, agent: Agent.state_dict()} that ``onboard
run`` and ``sim run`` write; ``episode`` is the number of episodes the learner had finished.
An agent file (:func:`export`) is an ``Agent.save`` document whose payload also holds
``exported_from``: the provenance of the checkpoint it was taken from, so a run started from
it still knows the robot (or humanoid condition) the agent learnt on.
"""
from __future__ import annotations

import statistics
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from onboard import formats
from onboard.agent import AGENT_FORMAT, AGENT_VERSION, Agent


class LearntError(ValueError):
    """An agent that cannot be had or does not fit: the message names the file and the fix."""


@dataclass(frozen=True)
class Learnt:
    agent: Agent
    source: Path
    source_sha256: str
    episode: int  # the episodes the learner had finished
    header: dict | None  # the source log's header; None for an agent file
    body: str | None  # what it learnt on: the robot, the humanoid condition or the task; None: unknown
    exported_from: dict | None = None  # an agent file's own provenance

    def provenance(self) -> dict[str, Any]:
        extra = {"exported_from": self.exported_from} if self.exported_from else {}
        return {"source": str(self.source), "source_sha256": self.source_sha256, "episode": self.episode,
                "body": self.body, **extra}


def _body(header: dict) -> str | None:
    for key in ("robot", "condition", "task"):
        if header.get(key):
            return str(header[key])
    return None


def checkpoints(contents: formats.LogContents) -> list[dict]:
    return [r for r in contents.records if r["type"] == "checkpoint"]


def load_learnt(path: Path, episode: int | None = None) -> Learnt:
    """The learner of a run log's last checkpoint (or of the one after ``episode`` episodes), or
    of an agent file (``onboard export``; ``episode`` must then be None)."""
    try:
        contents = formats.read_log(path)
    except formats.FormatError:
        if episode is not None:
            raise LearntError(f"{path}: --episode picks a checkpoint of a run log, and this is no run log") from None
        _, payload = formats.read_document(path, AGENT_FORMAT, (AGENT_VERSION,))  # FormatError names the file
        agent = Agent.from_state_dict(payload, source=str(path))
        origin = payload.get("exported_from")
        body = origin.get("body") if isinstance(origin, dict) else None
        return Learnt(agent, path, formats.file_digest(path), agent.episode, None, body, origin)
    found = checkpoints(contents)
    if not found:
        compact = any(r["type"] == "compacted" for r in contents.records)
        why = "it is a compact copy (`offline compact`); use the original log" if compact else \
            "the run stopped before its first checkpoint; use a log of a run that finished an episode"
        raise LearntError(f"{path}: this log holds no checkpoint of the learner: {why}")
    if episode is not None:
        chosen = [r for r in found if r["episode"] == episode]
        if not chosen:
            have = sorted({r["episode"] for r in found})
            listed = ", ".join(map(str, have[:8])) + (f", ... {have[-1]}" if len(have) > 8 else "")
            raise LearntError(f"{path}: no checkpoint after {episode} episodes; --episode can be {listed}")
        found = chosen
    record = found[-1]
    agent = Agent.from_state_dict(record["agent"], source=f"{path} (checkpoint after {record['episode']} episodes)")
    if agent.in_episode:  # checkpointed mid-episode (operator key [c]): the pending action is dropped
        agent.abort_episode()
    return Learnt(agent, path, formats.file_digest(path), int(record["episode"]), contents.header,
                  _body(contents.header))


def export(learnt: Learnt, out: Path) -> None:
    """Write the learner as an agent file (atomically), with where it came from."""
    formats.write_document(out, AGENT_FORMAT, AGENT_VERSION,
                           {**learnt.agent.state_dict(), "exported_from": learnt.provenance()})


def check_fits(learnt: Learnt, *, body: str, state_names: Sequence[str], what: str, method: str | None = None,
                bfset_digest: str | None = None) -> None:
    """LearntError (one line) unless the agent learnt on ``body`` (when that is known), reads
    the state ``state_names`` of ``what`` (its words for the body) and has ``method`` and the
    BF set ``bfset_digest`` where given."""
    config = learnt.agent.config
    if learnt.body is not None and learnt.body != body:
        raise LearntError(f"{learnt.source}: this agent learnt on the {learnt.body}, not on {what}; pass an agent "
                          f"learnt on {what}")
    names = tuple(config.state_names or ())
    if names != tuple(state_names):
        raise LearntError(f"{learnt.source}: this agent is not one of {what}: it reads the state "
                          f"({', '.join(names) or f'{config.state_dim} unnamed values'}), {what} gives "
                          f"({', '.join(state_names)}); pass an agent learnt on {what}")
    if method is not None and config.actions.method != method:
        raise LearntError(f"{learnt.source}: this agent's method is {config.actions.method}, not {method}; "
                          f"pass --method {config.actions.method}, or a {method} agent")
    if bfset_digest is not None and learnt.agent.bfset.digest != bfset_digest:
        raise LearntError(f"{learnt.source}: this agent learnt on another BF set (digest "
                          f"{learnt.agent.bfset.digest[:12]}, the given one {bfset_digest[:12]}); leave out the "
                          "BF-set option (the agent brings its own) or pass an agent of that BF set")


GREEDY = "greedy: tau = 0, ties to the lowest action index, no update"


def evaluation_header(learnt: Learnt, episodes: int, policy: str = GREEDY) -> dict[str, Any]:
    """The ``evaluation`` field of an evaluation log's header; ``offline`` keeps such logs apart."""
    return {**learnt.provenance(), "policy": policy, "episodes": episodes}


def summarize(records: Sequence[dict], goal_end: str | None = None) -> dict[str, Any]:
    """Each evaluation episode (index, return, end reason, seconds) and the mean ± SD of the
    returns (SD over episodes, n − 1; None below two). With ``goal_end`` (e.g. "wall"), also each episode's
    seconds to the goal when it ended there (else None), how many did and their mean."""
    episodes = [{"index": r["index"], "ret": r["ret"], "end_reason": r["end_reason"], "duration": r["duration"]}
                for r in records if r["type"] == "episode"]
    returns = [e["ret"] for e in episodes]
    summary: dict[str, Any] = {"episodes": episodes, "mean_return": statistics.fmean(returns) if returns else None,
                               "sd_return": statistics.stdev(returns) if len(returns) > 1 else None}  # JSON has no NaN
    if goal_end is not None:
        for e in episodes:
            e["time_to_goal"] = e["duration"] if e["end_reason"] == goal_end else None
        reached = [e["time_to_goal"] for e in episodes if e["time_to_goal"] is not None]
        summary.update(goal=goal_end, reached=len(reached),
                       mean_time_to_goal=statistics.fmean(reached) if reached else None)
    return summary


def summary_lines(summary: dict[str, Any], goal: str | None = None) -> list[str]:
    """The table ``onboard eval`` and ``sim eval`` print; ``goal`` names the goal (e.g. "the wall")."""
    head = f"{'episode':>7}  {'return':>9}  {'ended by':12}  {'seconds':>7}" + (f"  {'to ' + goal:>12}" if goal else "")
    lines = [head]
    for e in summary["episodes"]:
        line = f"{e['index']:>7}  {e['ret']:9.3f}  {e['end_reason']:12}  {e['duration']:7.1f}"
        if goal:
            line += f"  {'—' if e['time_to_goal'] is None else format(e['time_to_goal'], '.1f') + ' s':>12}"
        lines.append(line)
    n = len(summary["episodes"])
    sd = "—" if summary["sd_return"] is None else f"{summary['sd_return']:.3f}"
    mean = "—" if summary["mean_return"] is None else f"{summary['mean_return']:.3f}"
    lines.append(f"mean return {mean} ± {sd} (SD over {n} episodes)")
    if goal:
        time = summary["mean_time_to_goal"]
        lines.append(f"reached {goal} in {summary['reached']} of {n}" +
                     (f", after {time:.1f} s on average" if time is not None else ""))
    return lines
