"""``onboard run``: DCOB Q(λ) on a tethered Bioloid at 10 Hz (Sect. 7.2), or on the virtual one.

Every tick, on absolute deadlines: read the sensed joints and the IR sensor, add the
period's reward, finish the running action when its command sequence is done (the agent
learns and decides), and sync-write the next goal positions clamped to the joint limits.
Episodes start from the initial pose (reached smoothly), end at the time limit, the return
floor, an operator key, a servo overload or a fault. A servo that overloads (a jammed leg)
switches its own torque off; the episode ends there and the next one gives every servo its
torque limit back; a few episodes in a row that overload before their first action stop the
run. Torque is switched off on every way out. On the virtual robot a
:class:`~onboard.runtime.virtual.VirtualOperator` stands in for the person: it carries the
robot back in front of the wall before each episode (straightening its legs), presses
"touched the wall", "fell" where the robot's description says the operator reports falls
(the King Spider's fall is a turn-over), and otherwise "abort" when the robot has turned over
(a problem that ends the paper's episodes). An aborted episode keeps its return and is not
terminal: the learner bootstraps from where it stopped, as at the time limit.

The tick reads only what learning needs (the sensed joints and the IR). Health polling (one
servo temperature) happens after the tick's work, in the idle rest of the period, and only
when half of it is still ahead, so that a slow link (a CM-5 at 57 600 baud: ≈ 20 ms of reads
and 11 ms of sync write a tick) never delays the next tick. Before arming, a paced run times
the tick's bus work and warns when it leaves less than 30 % of the period free.

The log appears with the fresh learner's checkpoint as its first record, and gets another
after every episode, so a run killed at any moment (``kill -9`` included) loses at most the
episode in progress; a new log that never got an episode is removed when the run ends.
``--resume`` takes the learning options (:data:`LEARNING_OPTIONS`) from the log and refuses
one given with another value.
"""
from __future__ import annotations

import dataclasses
import math
import os
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

from onboard import formats, kernels, realtime
from onboard.actions import ActionConfig
from onboard.agent import Agent, AgentConfig, GreedyPolicy
from onboard.bfset import BFSet, grid_bfset
from onboard.learnt import Learnt, check_fits, load_learnt
from onboard.qlambda import QLambdaConfig
from onboard.robot import cm5
from onboard.robot.description import SHIPPED, IRCalibration, RobotDescription, load_description
from onboard.robot.protocol import LINK_BAUDS, CommError, DynamixelBus, PortError, ServoError
from onboard.robot.robot import Robot, TorqueOff
from onboard.runlog import open_run_log
from onboard.runtime.keys import OperatorKeys, legend
from onboard.runtime.loop import DeadlineClock, TickTimes, Watchdog
from onboard.runtime.reward import CrawlReward

EXIT_OK, EXIT_STOPPED, EXIT_FAULT = 0, 1, 3
MAX_BAUD = 4_500_000  # above any USB-serial adapter's top speed
MIN_TEMPERATURE, MAX_TEMPERATURE = 40, 80  # °C, what --max-temperature accepts (an AX-12 shuts down at 70 by default)
OVERHEATING_BIT, OVERLOAD_BIT = 4, 32  # Protocol 1.0 status error bits
TERMINAL_ENDS = ("wall", "fell")


@dataclass(frozen=True)
class RunConfig:
    """Everything ``onboard run`` was asked to do; written into the log header."""

    robot: str = "king-spider"
    port: str | None = None  # None: the virtual robot
    link: str = "direct"  # or "cm5": through a CM-5/CM-510 in pass-through mode
    baud: int | None = None  # None: the link's own (1 000 000 direct, 57 600 through a CM-5)
    method: str | None = "dcob"  # None, with agent: the agent's
    bf: str | None = None  # BF-set file; None: SkyAI's 3⁵ grid at {−1.7, 0, 1.7} rad, σ = 0.5
    episodes: int = 80  # the paper's King Spider protocol: 80 episodes a run (Figs. 12-14)
    max_episode_seconds: float = 50.0
    return_floor: float = -40.0  # SkyAI ends an episode when Σr ≤ −40
    fall_penalty: float = 4.0
    seed: int = 0
    log_dir: str = "logs"
    auto_start: bool = False
    resume: str | None = None
    agent: str | None = None  # start from this agent file or log's last checkpoint (a new run)
    clock: str = "lockstep"  # the virtual robot's clock; real robots always run in real time
    wall_distance: float = 0.4  # m, the virtual robot's start in front of the wall
    pose_seconds: float = 2.0
    latency_ms: float | None = None  # the adapter's latency; None: its FTDI latency_timer (sysfs), 0 on a pty
    watchdog_s: float = 1.0  # ticks failing in a row for this long (s of the 10 Hz clock) stop the run
    max_temperature: int = 65  # °C: a servo this hot pauses learning (the AX-12 shuts down at 70)
    max_overloads_in_row: int = 3  # episodes in a row that an overload ends before their first action: the run stops
    state_source: str = "measured"  # or "commanded": x from the last goal, as the original could
    rt_priority: int = 20  # SCHED_FIFO priority of a paced loop (onboard.realtime); 0: the normal policy


class RunError(RuntimeError):
    """Set-up problems: the message says what to do."""


class RunFault(RuntimeError):
    """The run stopped for the robot's safety (bus fault, overheating); the log says why."""


def default_bfset(description: RobotDescription) -> BFSet:
    """The BF set SkyAI used for the robot (``bf_grid`` of its description): 3 per DoF, either at
    {−1.7, 0, 1.7} rad with σ 0.5 (the King Spider), or from the lower to the upper limit of each
    DoF's sensed servo with σ 0.375 of the spacing (the Dinosaur, whose limits are narrow)."""
    n = description.n_dof
    if description.bf_grid == "joint-limits":
        low, high = description.sensed_limits()
        return grid_bfset(low, high, [3] * n, state_indices=range(n), names=description.dof_names, state_dim=n,
                          sigma=0.375 * (high - low) / 2,
                          provenance={"method": "grid", "source": "SkyAI Bioloid Dinosaur file (ngnet_z_q5_3.dat)"})
    return grid_bfset([-1.7] * n, [1.7] * n, [3] * n, state_indices=range(n), names=description.dof_names,
                      state_dim=n, sigma=0.5, provenance={"method": "grid", "source": "SkyAI Bioloid 5-DoF file"})


def agent_config(cfg: RunConfig, description: RobotDescription) -> AgentConfig:
    g = description.intervals
    actions = ActionConfig(method=cfg.method, q_indices=tuple(range(description.n_dof)),
                           control_period=description.control_period, intervals=g,
                           interval_ranges=tuple((0.5 * x, 1.5 * x) for x in g), grid_duration=description.control_period)
    return AgentConfig(actions=actions, qlambda=QLambdaConfig.bioloid(), state_dim=description.n_dof,
                       state_names=description.dof_names, seed=cfg.seed)


class Runner:
    def __init__(self, cfg: RunConfig, description: RobotDescription, robot: Robot, agent: Agent,
                 log: formats.LogWriter, keys: OperatorKeys, out: TextIO, operator=None) -> None:
        self.cfg, self.description, self.robot, self.agent, self.log, self.keys, self.out = (
            cfg, description, robot, agent, log, keys, out)
        self.operator = operator  # the virtual robot's stand-in for the person at the keyboard
        self.dt = description.control_period
        self.clock = DeadlineClock(self.dt, pace=cfg.port is not None or cfg.clock == "realtime")
        self.temperatures: dict[int, int] = {}
        self._health_index = 0
        self.max_torques: dict[int, int] = {}  # read before arming: what an overloaded servo is given back
        self.overloaded = False  # the last episode ended by a servo overload
        self.stuck_in_row = 0  # episodes in a row that a servo overload ended before their first action was done
        self.live = out.isatty() if hasattr(out, "isatty") else False
        self.status_shown = False  # the status line is on the terminal, without its newline
        self.log_kept = bool(cfg.resume)  # a new log is removed unless it gets an episode
        self._torque_off: TorqueOff | None = None  # the last verified torque-off

    def say(self, text: str) -> None:
        """A whole line; on a terminal it replaces the status line being redrawn there."""
        clear = "\r\033[K" if self.status_shown else ""
        self.status_shown = False
        print(f"{clear}{text}", file=self.out, flush=True)

    # ------------------------------------------------------------------ the run
    def run(self) -> int:
        try:
            self.robot.check_devices()
            self.max_torques = self.robot.read_max_torques()
            if self.clock.pace:  # lockstep: each sync write is a physics period, there is no cycle to time
                self._check_cycle()
            kernels.warm_up(announce=self.say)  # compile before the robot is armed
            if self.clock.pace:  # lockstep keeps no deadline
                realtime.freeze_heap()
                self.say(f"control loop: {realtime.request_fifo(self.cfg.rt_priority)}")
            self.robot.torque(True)
            if self.keys.enabled:
                self.say(legend())
            while self.agent.episode < self.cfg.episodes:
                outcome = self.episode()
                if outcome in ("quit", "emergency"):
                    return EXIT_OK if outcome == "quit" else EXIT_STOPPED
            return EXIT_OK
        except RunFault as exc:
            self.say(f"stopped: {exc}")
            self.say(f"{self.safe_torque_off().describe()}; fix the cause, then {self.next_step()}")
            return EXIT_FAULT
        except (CommError, PortError, ServoError) as exc:  # outside an episode (set-up, initial pose)
            self.fault(exc)
            return EXIT_FAULT
        except KeyboardInterrupt:  # Ctrl-C, SIGTERM: say what the torque-off achieved before leaving
            self.say(self.safe_torque_off().describe())
            raise
        finally:
            self.safe_torque_off()
            if self.clock.pace:
                realtime.request_normal()

    def _check_cycle(self) -> None:
        """Time the tick's bus work, holding the present pose (torque is still off)."""
        with self.robot.patient():  # a lost reply costs its retries, which the figures then show
            timing = self.robot.time_cycle(self.robot.read_state())
        ms = {key: timing[f"{key}_us"] / 1e3 for key in ("reads_p50", "write_p50", "cycle_p50", "cycle_p99")}
        free, bus = timing["free_fraction_p50"], self.robot.bus
        self.say(f"link cycle ({bus.link}, {bus.baud} baud): sensed joints + IR {ms['reads_p50']:.1f} ms, sync write "
                 f"{ms['write_p50']:.1f} ms; p50 {ms['cycle_p50']:.1f} ms, p99 {ms['cycle_p99']:.1f} ms: {free:.0%} "
                 f"of the {self.dt * 1e3:.0f} ms period free")
        if free < Robot.MIN_FREE_FRACTION:
            self.say(f"warning: the link leaves less than {Robot.MIN_FREE_FRACTION:.0%} of the period free, so ticks "
                     "will run late; set the adapter's latency_timer to 1, lower the servos' return delay time, or use a "
                     "USB2Dynamixel/U2D2 at 1 Mbps")

    def safe_torque_off(self) -> TorqueOff:
        """Torque off, verified servo by servo (waiting for a re-plugged port); says so once
        when the port has to come back, and names the servos that did not confirm."""
        gone = not os.path.exists(self.robot.bus.port_name)
        if gone and self._torque_off is not None and not self._torque_off.ok:
            return self._torque_off  # waited for it already: once is enough
        if gone:
            self.say(f"the port {self.robot.bus.port_name} vanished: plug the cable back in within "
                     f"{self.robot.replug_wait_s:.0f} s to switch the torque off, or switch the robot's power off")
        self._torque_off = self.robot.torque_off()
        if not self._torque_off.ok:
            self.say(self._torque_off.describe())
        return self._torque_off

    def fault(self, exc: Exception) -> None:
        self.say(f"fault: {exc}")
        self.log.write("fault", episode=self.agent.episode, error=type(exc).__name__, message=str(exc))
        self.checkpoint()
        torque = self.safe_torque_off().describe()
        if self.log_kept:
            self.say(f"{torque}; fix the cause, then {self.next_step()}")
        else:
            self.say(f"{torque}; fix the cause, then run the same command again (no episode ran)")

    def next_step(self) -> str:
        """What to do once the cause of a fault is fixed."""
        return f"continue with `onboard run --resume {self.log.path}`"

    def checkpoint(self) -> None:
        self.log.write("checkpoint", episode=self.agent.episode, agent=self.agent.state_dict())
        self.log.sync()

    # ------------------------------------------------------------------ one episode
    def episode(self) -> str:
        cfg, robot, agent = self.cfg, self.robot, self.agent
        if self.overloaded:  # an overloaded servo switched its torque off: give it back for the move ...
            robot.restore_torque_limits(self.max_torques)
        robot.move_to(self.description.initial_dof, cfg.pose_seconds, self.dt, sleep=self.clock.pace)
        if self.operator is not None:
            self.operator.prepare_episode()
        if not cfg.auto_start:
            self.say(f"episode {agent.episode}: robot in its initial pose; press [s] to start")
            if self.keys.wait_for("start") != "start":
                return "quit"
        if self.overloaded:  # ... and again once the operator has freed the legs (one still caught trips again)
            robot.restore_torque_limits(self.max_torques)
        reward = CrawlReward(self.dt, self.description.reward_gain)
        distance = self.description.ir_calibration.distance
        with robot.patient():  # before the first tick: no deadline yet
            x = robot.read_state(alarms_ok=True)  # an alarm ends the episode at its first tick, like any other
            ir_start = robot.read_ir()
        reward(distance(ir_start))  # pre-warms the filter on the first reading
        self.clock.reset()
        times = TickTimes(period=self.dt)
        alpha, tau = agent.alpha, agent.tau
        decision = agent.begin_episode(x)
        commanded = x
        t = action_start = 0.0
        action_x, action_ir, action_goals = x, [], []
        period = actions = bus_errors = 0
        watchdog = Watchdog(self.dt, cfg.watchdog_s)
        errors_before = robot.comm_errors  # every failed transaction, the retried ones too
        stale_before = robot.stale_replies
        action_reward = ret = 0.0
        end = fault = ""
        tick = -1
        while not end:
            late = self.clock.wait()
            tick += 1
            times.started(tick, late)
            bus_start = time.perf_counter()
            tick_errors = robot.comm_errors
            try:
                measured, ir = robot.read_tick()
                watchdog.ok()
            except CommError as exc:
                bus_errors = robot.comm_errors - errors_before
                times.ended(time.perf_counter() - bus_start, robot.comm_errors - tick_errors, lost=True)
                if stopped := watchdog.failed(self.clock.ticks):
                    end, fault = "fault", f"{stopped}: {exc}"
                continue
            except (PortError, ServoError) as exc:
                end, fault = self._failure(exc), str(exc)
                break
            x = commanded if cfg.state_source == "commanded" else measured
            bus_time = time.perf_counter() - bus_start
            r = reward(distance(ir))
            action_reward += r
            ret += r
            action_ir.append(ir)
            t += self.dt
            end = self._end_reason(t, ret)
            if end == "pause":
                end = self._pause()
            if end:
                break
            compute_start = time.perf_counter()
            if period >= decision.motion.n_periods:
                self._log_action(t, action_start, action_x, decision, action_reward, action_ir, action_goals)
                decision = agent.step(action_reward, x)
                actions += 1
                action_reward, period, action_start, action_x, action_ir, action_goals = 0.0, 0, t, x, [], []
            commanded = decision.motion.target(period, x)
            compute = time.perf_counter() - compute_start
            write_start = time.perf_counter()
            sent = None
            try:
                robot.command(commanded)
                sent = commanded.tolist()
            except (PortError, ServoError) as exc:
                end, fault = self._failure(exc), str(exc)
            except CommError:
                pass  # counted by the robot; the next tick sends the goals again
            action_goals.append(sent)
            times.add(late, compute, bus_time + time.perf_counter() - write_start)
            times.ended(time.perf_counter() - bus_start, robot.comm_errors - tick_errors, lost=False)
            if not end:
                end, fault = self._poll_health()
            bus_errors = robot.comm_errors - errors_before
            period += 1
            self._status(agent.episode, t, ret, decision.index, reward.distance, times, bus_errors)
        if end in ("emergency", "fault", "overheat"):
            self.safe_torque_off()
        bus_errors = robot.comm_errors - errors_before
        if end == "fell":
            action_reward -= cfg.fall_penalty
            ret -= cfg.fall_penalty
        self._log_action(t, action_start, action_x, decision, action_reward, action_ir, action_goals)
        agent.end_episode(action_reward, x, terminal=end in TERMINAL_ENDS)
        summary = times.summary()
        self.log.write("episode", index=agent.episode - 1, ret=ret, steps=actions + 1, duration=t, end_reason=end,
                       fault=fault, alpha=alpha, tau=tau, ir_start=ir_start, bus_errors=bus_errors,
                       stale_replies=robot.stale_replies - stale_before, timing=summary,
                       temperatures=dict(self.temperatures))
        self.log_kept = True
        self.checkpoint()
        self.say(f"episode {agent.episode - 1}: return {ret:7.3f}, {actions + 1} actions, {t:5.1f} s, "
                 f"ended by {end}{': ' + fault if fault else ''}; loop free "
                 f"{summary.get('free_fraction_p50', math.nan):.0%} of each period, {summary.get('overruns', 0)} "
                 f"overruns, {bus_errors} bus errors")
        if end == "fault":
            raise RunFault(fault)
        self.overloaded = end == "overload"
        # learning jams legs now and then; an overload before the first action is done, episode after episode, is a
        # leg that stays jammed
        self.stuck_in_row = self.stuck_in_row + 1 if self.overloaded and actions == 0 else 0
        if self.stuck_in_row >= cfg.max_overloads_in_row:
            raise RunFault(f"{self.stuck_in_row} episodes in a row ended by a servo overload before their first action "
                           f"was done ({fault}); look for a jammed leg or a cable caught in a joint")
        if self.overloaded:
            self.say("a servo overloaded and switched its torque off: its torque limit is restored before the next "
                     "episode")
        if end == "overheat":
            return self._cool_down()
        return end

    def _poll_health(self) -> tuple[str, str]:
        """One temperature read, round robin, after the tick's work and outside its timing,
        when half the period is still ahead (so it never delays the next tick); a servo at
        the limit pauses learning. Returns (end, fault) as the loop takes them."""
        if self.clock.pace and self.clock.time_left() < 0.5 * self.dt:
            return "", ""
        ids = self.description.servo_ids
        dxl_id = ids[self._health_index % len(ids)]
        self._health_index += 1
        try:
            self.temperatures[dxl_id] = self.robot.read_temperature(dxl_id)
        except CommError:
            return "", ""  # counted by the robot; the servo's turn comes again
        except (PortError, ServoError) as exc:
            return self._failure(exc), str(exc)
        return ("overheat" if self.temperatures[dxl_id] >= self.cfg.max_temperature else ""), ""

    def _failure(self, exc: PortError | ServoError) -> str:
        """How a bus or servo error ends the episode: a servo's own overheating alarm (its
        temperature is past its limit before the health poll came round to it) pauses
        learning like the health poll does; an overload alarm (a jammed or blocked leg: the
        servo has switched its torque off) ends the episode, and the next one restores the
        torque limits; anything else is a fault."""
        if isinstance(exc, ServoError) and exc.bits & OVERHEATING_BIT:
            self.temperatures[exc.dxl_id] = max(self.temperatures.get(exc.dxl_id, 0), self.cfg.max_temperature)
            return "overheat"
        if isinstance(exc, ServoError) and exc.bits & OVERLOAD_BIT:
            return "overload"
        return "fault"

    def _cool_down(self) -> str:
        hot = {i: c for i, c in self.temperatures.items() if c >= self.cfg.max_temperature}
        self.say(f"servo(s) {hot} at or above {self.cfg.max_temperature} °C, so that they can cool: "
                 f"{self.safe_torque_off().describe()}")
        if self.cfg.auto_start:
            raise RunFault(f"overheating servos {sorted(hot)}; let them cool, then --resume")
        self.say("press [s] when they have cooled down to continue")
        if self.keys.wait_for("start") != "start":
            return "quit"
        self.temperatures.clear()
        self.robot.torque(True)
        return "overheat"

    def _status(self, episode: int, t: float, ret: float, action: int, distance: float, times: TickTimes,
                bus_errors: int) -> None:
        if not self.live or len(times.lateness) % 5:
            return
        recent = sorted(times.lateness[-100:])  # the last 10 s at 10 Hz
        late_p99 = 1e3 * recent[min(len(recent) - 1, int(0.99 * len(recent)))]
        hottest = max(self.temperatures.values(), default=math.nan)
        self.status_shown = True
        print(f"\r\033[Kep {episode:3d}  t {t:5.1f} s  return {ret:7.3f}  action {action:4d}  IR {distance:5.2f} "
              f"{self.description.ir_calibration.unit}  late p99 {late_p99:5.1f} ms  bus errors {bus_errors}  "
              f"hottest {hottest:4.0f} °C", end="", file=self.out, flush=True)

    def _end_reason(self, t: float, ret: float) -> str:
        for command in self.keys.poll() + (self.operator.poll() if self.operator is not None else []):
            if command in ("wall", "fell", "abort", "quit", "emergency", "pause"):
                return command
            if command == "checkpoint":
                self.checkpoint()
                self.say("checkpoint saved")
        if t >= self.cfg.max_episode_seconds - 1e-9:
            return "time-limit"
        if ret <= self.cfg.return_floor:
            return "return-floor"
        return ""

    def _pause(self) -> str:
        self.say("paused: the robot holds its pose; [p] resumes")
        typed = self.keys.wait_for("pause")
        self.clock.reset()
        return "" if typed == "pause" else typed

    def _log_action(self, t: float, start: float, x, decision, reward: float, ir: list[int],
                    goals: list[list[float] | None]) -> None:
        """``ir``: the IR readings of the action's ticks; ``goals``: the DoF targets each of its ticks
        sent (None: the write failed). Read in order, an episode's ticks are reading, goals, reading,
        goals, ..., reading: what ``sim replay`` needs to rebuild it on the virtual robot."""
        self.log.write("action", episode=self.agent.episode, t=start, x=x, action=decision.index, u=decision.u,
                       R=reward, duration=t - start, ir=ir, goals=goals)


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


# Options that define what is learned. ``--resume`` takes them from the log and refuses one
# given with another value: the checkpoint's learner was made for them. The others only steer
# the run (episodes, port, link, keys, clock, safety limits) and may change.
LEARNING_OPTIONS = {"robot": "--robot", "method": "--method", "bf": "--bf", "seed": "--seed",
                    "max_episode_seconds": "--max-episode-seconds", "state_source": "--state",
                    "wall_distance": "--wall-distance", "return_floor": "the return floor",
                    "fall_penalty": "the fall penalty"}


def check_options(cfg: RunConfig) -> None:
    """RunError naming the first option that cannot be run, and what would work."""
    finite = math.isfinite
    if cfg.state_source not in ("measured", "commanded"):
        raise RunError(f"--state {cfg.state_source}: use measured or commanded")
    if not (finite(cfg.wall_distance) and 0 < cfg.wall_distance < 10):
        raise RunError(f"--wall-distance {cfg.wall_distance}: the virtual robot starts 0–10 m from the wall")
    if cfg.link not in LINK_BAUDS:
        raise RunError(f"--link {cfg.link}: use {' or '.join(LINK_BAUDS)}")
    if cfg.baud is not None and not 0 < cfg.baud <= MAX_BAUD:
        raise RunError(f"--baud {cfg.baud}: give the port speed in bps, 1–{MAX_BAUD} (1000000 for a "
                       f"USB2Dynamixel/U2D2, 57600 through a CM-5), or leave it out for the link's own")
    if not (finite(cfg.max_episode_seconds) and cfg.max_episode_seconds > 0):
        raise RunError(f"--max-episode-seconds {cfg.max_episode_seconds}: give the episode time limit in seconds, "
                       "more than 0 (the paper's is 50)")
    if cfg.episodes < 1:
        raise RunError(f"--episodes {cfg.episodes}: a run has at least 1 episode")
    if cfg.seed < 0:
        raise RunError(f"--seed {cfg.seed}: seeds are integers from 0")
    if not MIN_TEMPERATURE <= cfg.max_temperature <= MAX_TEMPERATURE:
        raise RunError(f"--max-temperature {cfg.max_temperature}: give {MIN_TEMPERATURE}–{MAX_TEMPERATURE} °C (the "
                       "AX-12 shuts itself down at 70 °C; 65 leaves room to cool)")
    if not (finite(cfg.watchdog_s) and cfg.watchdog_s > 0):
        raise RunError(f"--watchdog-seconds {cfg.watchdog_s}: give the seconds of failed ticks in a row that stop "
                       "the run, more than 0 (1.0 by default)")
    if cfg.max_overloads_in_row < 1:
        raise RunError(f"--max-overloads {cfg.max_overloads_in_row}: give at least 1 (episodes in a row that an "
                       "overload ends before their first action; 3 by default)")
    if not 0 <= cfg.rt_priority <= realtime.MAX_PRIORITY:
        raise RunError(f"--rt-priority {cfg.rt_priority}: give 1–{realtime.MAX_PRIORITY} (SCHED_FIFO), or 0 for the "
                       "normal scheduling policy")
    if not (finite(cfg.pose_seconds) and cfg.pose_seconds > 0):
        raise RunError(f"pose seconds {cfg.pose_seconds}: the move to the initial pose takes more than 0 s")
    if cfg.bf is not None and not Path(cfg.bf).is_file():
        raise RunError(f"--bf {cfg.bf}: no such file; give a BF-set file (`offline alloc` writes one), or leave --bf "
                       "out for SkyAI's grid")


def check_port_exists(port: str | None) -> None:
    """PortError (a device fault, exit 3, as in firmware-tools) for a device path that is not there,
    before anything is written."""
    if port is not None and port.startswith("/") and not Path(port).exists():
        raise PortError(f"--port {port}: no such device; plug in the USB2Dynamixel/U2D2 (or the CM-5's cable) "
                        "and give its path (ls /dev/ttyUSB* /dev/serial/by-id/), or leave --port out for the "
                        "virtual robot")


def robot_description(robot: str) -> RobotDescription:
    """The description ``--robot`` names: ``sim`` is the virtual King Spider."""
    return load_description("king-spider" if robot == "sim" else robot)


def log_header(cfg: RunConfig, description: RobotDescription) -> dict:
    """What a run log's header says about the run, beside the learner (see :func:`open_run_log`)."""
    return dict(task="crawl", robot=description.name, robot_source=description.source,
                run_config=dataclasses.asdict(cfg), episodes=cfg.episodes)


def run_header(path: Path) -> dict:
    """The header of an ``onboard run`` log (RunError for any other file)."""
    header = formats.read_log(path).header
    if header.get("task") != "crawl" or not isinstance(header.get("run_config"), dict):
        raise RunError(f"--resume {path}: not a log of `onboard run` (its header has no run configuration); "
                       "resume a log with the command that wrote it")
    return header


def resumed_config(log: str, given: dict) -> RunConfig:
    """The configuration of ``--resume LOG``: the log's learning options and episode count,
    then the options ``given`` now (a learning one given with another value is refused by
    :func:`check_resume` when the run starts); the other options are as given or their defaults."""
    logged = run_header(Path(log))["run_config"]
    kept = {key: logged[key] for key in (*LEARNING_OPTIONS, "episodes") if key in logged}
    return RunConfig(**{**kept, **given, "resume": log})


def check_resume(cfg: RunConfig, header: dict) -> None:
    """RunError naming the first learning option of ``cfg`` that is not the log's."""
    logged = header["run_config"]
    for key, option in LEARNING_OPTIONS.items():
        now, then = getattr(cfg, key), logged.get(key, getattr(RunConfig, key))
        if key == "robot":  # the same robot by another name (sim, a copy of its file) is the same robot
            same = robot_description(now).name == header["robot"]
        elif key == "bf":
            same = now == then or (now is not None and then is not None
                                   and BFSet.load(now).digest == header["bfset_digest"])
        else:
            same = now == then
        if not same:
            learned = f"without {option}" if then is None else f"with {option} {then}"
            raise RunError(f"{option} {now}: {cfg.resume} was learned {learned}, and its learner cannot go on "
                           f"with another; resume {learned} (or leave {option} out), or start a new run")


def open_learner_log(cfg: RunConfig, description: RobotDescription, learnt: Learnt | None = None
                     ) -> tuple[Agent, formats.LogWriter]:
    """The learner and its log: a resumed log's last checkpoint, or a new log whose first record
    is the checkpoint of a fresh learner, or of ``learnt`` carried over (``--agent``), so a
    kill at any moment leaves a log to resume."""
    if cfg.resume:
        path = Path(cfg.resume)
        check_resume(cfg, run_header(path))
        checkpoints = [r for r in formats.read_log(path).records if r["type"] == "checkpoint"]
        if not checkpoints:
            raise RunError(f"{path}: this log holds no checkpoint to resume from; start a new run instead")
        agent = Agent.from_state_dict(checkpoints[-1]["agent"], source=cfg.resume)
        if agent.in_episode:
            agent.abort_episode()
        return agent, formats.LogWriter(path, resume=True)
    if learnt is not None:
        agent, origin = learnt.agent, {"agent_source": learnt.provenance()}
    else:
        bfset = BFSet.load(cfg.bf) if cfg.bf else default_bfset(description)
        agent, origin = Agent(agent_config(cfg, description), bfset), {}
    try:
        log = open_run_log(Path(cfg.log_dir), f"{description.name}-{cfg.method}-seed{cfg.seed}", agent,
                           checkpoint=True, **log_header(cfg, description), **origin)
    except OSError as exc:
        raise RunError(f"--log-dir {cfg.log_dir}: cannot write a log there ({exc.strerror}); give a folder you can "
                       "write to") from None
    return agent, log


def _discard_if_no_episode(log: formats.LogWriter, out: TextIO) -> None:
    """A new log that never got an episode (the run failed or stopped in its set-up) is removed:
    it holds nothing a new run would not start from."""
    if not any(r["type"] == "episode" for r in formats.read_log(log.path).records):
        log.path.unlink()
        print(f"no episode ran: {log.path} removed", file=out, flush=True)


def run(cfg: RunConfig, out: TextIO = sys.stderr) -> int:
    """Set up (description, BF set, agent, log, port or virtual robot) and run.

    SIGTERM is turned into KeyboardInterrupt, so a stopped run takes the same way out as
    Ctrl-C: torque off, log closed; only the episode in progress is lost.
    """
    if cfg.resume and cfg.agent:
        raise RunError("--agent starts a new run and --resume continues one; pass one of them")
    cfg, description = prepare(cfg)
    learnt = None
    if cfg.agent:
        cfg, learnt = _carried_agent(cfg, description)
    agent, log = open_learner_log(cfg, description, learnt)
    print(f"log: {log.path}", file=out, flush=True)
    try:
        return drive(cfg, description, agent, log, out)
    finally:
        if not cfg.resume:
            _discard_if_no_episode(log, out)


def _carried_agent(cfg: RunConfig, description: RobotDescription) -> tuple[RunConfig, Learnt]:
    """The learner of ``cfg.agent``, checked against the robot, the method and the BF set asked
    for, as the start of a new run (its episodes and schedules from 0)."""
    learnt = load_learnt(Path(cfg.agent))
    check_fits(learnt, body=description.name, state_names=description.dof_names, what=f"the {description.name}",
               method=cfg.method, bfset_digest=BFSet.load(cfg.bf).digest if cfg.bf else None)
    learnt.agent.start_over()
    return dataclasses.replace(cfg, method=learnt.agent.config.actions.method), learnt


def prepare(cfg: RunConfig) -> tuple[RunConfig, RobotDescription]:
    """Check the options and load the robot's description; returns the config as the log
    records it (the link's speed filled in)."""
    check_options(cfg)
    check_port_exists(cfg.port)
    cfg = dataclasses.replace(cfg, baud=cfg.baud or LINK_BAUDS[cfg.link])  # the log records the speed used
    description = robot_description(cfg.robot)
    if not cfg.auto_start and not sys.stdin.isatty():
        raise RunError("standard input is not a terminal, so the start key cannot be read: pass --auto-start")
    return cfg, description


def drive(cfg: RunConfig, description: RobotDescription, agent: Agent | GreedyPolicy, log: formats.LogWriter,
          out: TextIO, runner: type[Runner] = Runner) -> int:
    """Reach the robot at ``cfg.port``, or start the virtual one, and run ``runner`` there with
    the operator keys; the log is closed on the way out."""
    signal.signal(signal.SIGTERM, _interrupt)  # from here a stopped run takes the way out that keeps its log
    with log, OperatorKeys(out=out) as keys:
        if cfg.port is not None:
            return _run_on(cfg.port, cfg, description, agent, log, keys, out, runner=runner)
        return _run_virtual(cfg, description, agent, log, keys, out, runner)


def _run_virtual(cfg: RunConfig, description: RobotDescription, agent: Agent | GreedyPolicy,
                 log: formats.LogWriter, keys: OperatorKeys, out: TextIO, runner: type[Runner]) -> int:
    """Start the virtual robot of ``description`` (``sim bioloid``) and run on it."""
    from onboard.runtime.virtual import VirtualOperator, VirtualRobotProcess

    # sim bioloid's own process: a description file by its full path (it is the kit whose IDs it has)
    robot = description.name if cfg.robot in (*SHIPPED, "sim") else str(Path(cfg.robot).resolve())
    virtual = VirtualRobotProcess(robot, clock=cfg.clock, control_period=description.control_period,
                                  wall_distance=cfg.wall_distance, seed=cfg.seed,
                                  controller="cm5" if cfg.link == "cm5" else None)
    with virtual as port:
        behind = ", behind a virtual CM-5" if cfg.link == "cm5" else ""
        print(f"virtual {description.name} on {port} ({cfg.clock} clock{behind})", file=out, flush=True)
        if virtual.ir_calibration:  # the virtual sensor comes calibrated, as a user's would be
            c = virtual.ir_calibration
            description = dataclasses.replace(description, ir_calibration=IRCalibration(
                c["model"], float(c["a"]), float(c["b"]), c["unit"]))
        operator = VirtualOperator(virtual, presses_fell=description.operator_reports_falls)
        return _run_on(port, cfg, description, agent, log, keys, out, operator, runner)


def _run_on(port: str, cfg: RunConfig, description: RobotDescription, agent: Agent, log: formats.LogWriter,
            keys: OperatorKeys, out: TextIO, operator=None, runner: type[Runner] = Runner) -> int:
    if cfg.link == "cm5":
        print(f"link: CM-5/CM-510 on {port} at {cfg.baud} baud; entering pass-through, which needs the controller "
              f"in manage mode ({cm5.MANAGE_MODE_STEPS}); only a power cycle leaves pass-through", file=out, flush=True)
    # On the lockstep virtual robot nothing is real time: long packet timeouts, and a tick's
    # read is tried again whatever the time it took (TimeoutPolicy.tick_retry).
    lockstep = cfg.port is None and cfg.clock == "lockstep"
    with DynamixelBus(port, cfg.baud, latency_ms=cfg.latency_ms, link=cfg.link, lockstep=lockstep,
                      probe_ids=(description.servo_ids[0], description.ir_sensor_id)) as bus:
        print(f"link: {bus.timing.describe()}", file=out, flush=True)
        robot = Robot(bus, description, tick_retry=bus.timing.tick_retry(description.control_period))
        return runner(cfg, description, robot, agent, log, keys, out, operator).run()

