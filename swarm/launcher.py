"""`swarm launch`: the world, its router and N agents as separate OS processes, supervised.

By default the world process is the run's Zenoh router (one hop: each frame goes from the world straight
to its agent; every other process connects to the world as an authenticated client under the run's access
control); with ``router=True`` a separate `swarm router` process sits between them all (two hops). The
launcher shows one progress line fed by the world's status (it listens as the read-only recorder
role), restarts an agent that dies (it resumes from its own checkpoint and rejoins), restarts a world that
dies (up to ``world_restarts`` times: it resumes from its own checkpoint, `world.server.WorldJournal`), and
stops every process it started, by PID, at the end of the run or on Ctrl-C.

A world restart with one hop: the world is the router, so its death takes every client's router with it. The
new world listens again on the same endpoint, with the same credentials and access control (they are in the
run folder), and every client's Zenoh session reconnects to it on its own (Zenoh retries a client's configured
endpoints), declaring its subscriptions and presence tokens again: the world sees the agents present and sends
each the frame of the step it resumed at. With ``router=True`` only the world's own link goes and comes back.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from swarm.fabric.keyspace import validate_run_name
from swarm.processes import Child

POLICIES = ("ip", "sp")
GATEWAY_LAND_TIMEOUT_S = 60.0
"""Longest a HITL gateway waits for its vehicle to land and disarm when the session ends."""
WORLD_ROUTER_WAIT_S = 900.0
"""One hop: the world starts first and waits this long at most for the processes started after it."""
WORLD_ROUTER_LINGER_S = 600.0
"""One hop: the world's router serves this long at most after the run; the launcher stops it sooner, last."""
MODES = ("train", "fly")


@dataclass(frozen=True)
class LaunchConfig:
    """A whole swarm session on one host (each process can also be started alone, on other hosts)."""

    scenario: str = "s1"
    """Scenario name or TOML path."""
    agents: int = 3
    """Number of agent processes (UAVs); must match the scenario."""
    algo: str = "c51-duel"
    """Learner: c51-duel, duel or dqn."""
    policy: str = "ip"
    """'ip': one agent process per UAV; 'sp': one central agent for all (the shared-policy baseline)."""
    mode: str = "train"
    """'train' or 'fly'."""
    preset: str = "cpu"
    """Learner preset: cpu or paper."""
    steps: int | None = None
    """World steps before the run ends; None: the learner config's steps (train) or until Ctrl-C (fly)."""
    episodes: int | None = None
    """Episodes before the run ends (fly mode); None: no limit."""
    seed: int = 0
    """Run seed: world episodes and learner i's seed + i."""
    run: str = "swarm"
    """Run name: the key prefix and the folder under runs/."""
    out: Path = Path("runs/swarm")
    """Run folder: credentials, configs, agent checkpoints, logs (`swarm launch` gives each launch a new one)."""
    policy_dir: Path | None = None
    """Fly mode: folder with uav<i>.pt (exported policies or learner checkpoints) for each UAV, or central.pt
    with --policy sp; None: the policies shipped for the scenario (agents/policies)."""
    port: int | None = None
    """Router port on 127.0.0.1 (the world's, or the separate router's); None picks a free one."""
    listen: str | None = None
    """Router listen endpoint (e.g. tcp/0.0.0.0:7447 for other hosts); overrides port."""
    tls: bool = False
    """TLS with client certificates on every link (`swarm.fabric.tls`): the router listens on tls/, makes the
    run's CA and each role's key and certificate in OUT/creds/tls/ with the credentials, and every process connects
    with its own; user/password and the access control stay on top. A ``listen`` of tls/ means the same."""
    router: bool = False
    """Run a separate `swarm router` process that the world joins as a client (two hops); False: the world
    process is the router (one hop), with the same credentials and access control."""
    render_workers: int = 0
    """Processes of the world that render some of each step's cameras while it renders the others (replicas of
    its env, so the frames are the same bytes); 0: the world renders them all. HITL renders in the world alone.
    They pay only where a core is free while the world renders (not on a busy 2-core machine)."""
    early_release: bool = True
    """Lockstep: the world publishes a UAV's next frame as soon as its own action is in where no other UAV can
    change it (`world.release`); False: strict lockstep. The frames and outcomes are the same either way."""
    lockstep_timeout_s: float = 5.0
    """Longest wait of the world for one agent's action."""
    rate_hz: float | None = None
    """Real-time stepping rate (fly demos, HITL); None: lockstep."""
    world_timeout_s: float = 60.0
    """Agents exit after this long without observations."""
    checkpoint_every: int = 5000
    """Agent checkpoints, in transitions."""
    restart_agents: bool = True
    """Restart an agent that dies, from its last checkpoint."""
    world_restarts: int = 3
    """Times a world that dies is restarted within the session, from its checkpoint (OUT/world/state.jsonl):
    in train mode at the step it died at (the agents re-synchronise, no step stored twice or lost), in fly mode
    at the next episode (a world_restart event in the recording marks the gap). 0: the session ends with its
    world. HITL sessions do not restart their world (the vehicles are in the air)."""
    train_overrides: dict[str, Any] = field(default_factory=dict)
    """Learner config fields to change from the preset."""
    trace: Path | None = None
    """If set, the world writes every step's actions and rewards there (JSON lines)."""
    record: Path | None = None
    """If set, a recorder process writes the whole session to this MCAP file."""
    view: str | None = None
    """If set (HOST:PORT), a viewer process serves the session live to Foxglove there."""
    hitl: bool = False
    """Hardware in the loop: a MAVLink gateway per UAV flies its actions with PX4 inside the scenario's city (its
    geofence), and the world (real time) renders each camera where the autopilot actually flew; between episodes
    the vehicles fly back to their starts, and at the end every gateway lands its vehicle."""
    emulate: bool = False
    """HITL against one PX4 emulator per UAV instead of real autopilots."""
    mavlink: dict[int, str] = field(default_factory=dict)
    """HITL without emulation: each UAV's autopilot connection string (pymavlink URL or serial device)."""
    target_sysid: dict[int, int] = field(default_factory=dict)
    """HITL: each UAV's autopilot system id (PX4 ``MAV_SYS_ID``) where it is not 1 (SITL instance i has i+1)."""
    overwrite: bool = False
    """Use ``out`` even if it already holds files (a previous session's recording and pictures are replaced)."""
    latest: Path | None = None
    """If set, a symbolic link made to point at ``out`` once the session starts (runs/latest)."""

    def __post_init__(self) -> None:
        validate_run_name(self.run)
        _check_int("agents", self.agents, 1)
        _check_int("steps", self.steps, 1, optional=True)
        _check_int("episodes", self.episodes, 1, optional=True)
        _check_int("seed", self.seed, 0)
        _check_int("port", self.port, 1, 65535, optional=True)
        _check_int("checkpoint_every", self.checkpoint_every, 1)
        _check_int("render_workers", self.render_workers, 0, 16)
        _check_int("world_restarts", self.world_restarts, 0, 1000)
        _check_float("lockstep_timeout_s", self.lockstep_timeout_s)
        _check_float("world_timeout_s", self.world_timeout_s)
        _check_float("rate_hz", self.rate_hz, optional=True)
        if self.tls and self.listen is not None:
            from swarm.fabric.tls import require_tls

            require_tls([self.listen], "--listen")
        if self.policy not in POLICIES:
            raise ValueError(f"policy={self.policy!r} is unknown: one of {', '.join(POLICIES)} is allowed")
        if self.mode not in MODES:
            raise ValueError(f"mode={self.mode!r} is unknown: one of {', '.join(MODES)} is allowed")
        if self.agents < 1:
            raise ValueError(f"agents={self.agents!r} is out of range: >= 1 is allowed")
        if self.mode == "fly" and self.policy_dir is None and self.policy == "sp":
            raise ValueError("fly mode with --policy sp needs policy_dir, a folder with central.pt")
        if self.hitl:
            if self.mode != "fly":
                raise ValueError("--hitl flies trained policies: it needs --mode fly")
            if self.rate_hz is None:
                raise ValueError("--hitl needs a real-time rate (rate_hz)")
            if not self.emulate and sorted(self.mavlink) != list(range(self.agents)):
                raise ValueError(
                    f"--hitl without --emulate needs --mavlink uav_<i>=URL for every UAV 0..{self.agents - 1}, "
                    f"got {sorted(self.mavlink)}"
                )
            unknown = sorted(set(self.target_sysid) - set(range(self.agents)))
            bad = [n for n in self.target_sysid.values() if not (isinstance(n, int) and 1 <= n <= 255)]
            if unknown or bad:
                raise ValueError(f"target_sysid={self.target_sysid!r}: UAVs 0..{self.agents - 1} and ids 1..255 "
                                 "are allowed")
        elif self.emulate or self.mavlink or self.target_sysid:
            raise ValueError("--emulate, --mavlink and --target-sysid belong to --hitl")


def _check_int(name: str, value: Any, low: int, high: int | None = None, *, optional: bool = False) -> None:
    if value is None and optional:
        return
    ok = isinstance(value, int) and not isinstance(value, bool) and value >= low and (high is None or value <= high)
    if not ok:
        allowed = f"an integer in {low}..{high}" if high is not None else f"an integer >= {low}"
        raise ValueError(f"{name}={value!r} is out of range: {allowed} is allowed")


def _check_float(name: str, value: Any, *, optional: bool = False) -> None:
    if value is None and optional:
        return
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value) and value > 0
    if not ok:
        raise ValueError(f"{name}={value!r} is out of range: a finite number > 0 is allowed")


def new_run_folder(root: Path, run: str, now: float | None = None) -> Path:
    """A folder under ``root`` that does not exist yet: ``<run>-YYYYmmdd-HHMMSS`` (UTC), with ``-2``, ``-3``, ...
    added when a session of the same second took it."""
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime(time.time() if now is None else now))
    folder = Path(root) / f"{run}-{stamp}"
    n = 1
    while folder.exists() or folder.is_symlink():
        n += 1
        folder = Path(root) / f"{run}-{stamp}-{n}"
    return folder


def point_link(link: Path, target: Path) -> bool:
    """Make ``link`` a symbolic link to ``target`` (relative when both share a folder), replacing only a link.
    Returns False, touching nothing, when ``link`` is a real file or folder."""
    link, target = Path(link), Path(target)
    if link.exists() and not link.is_symlink():
        return False
    pointed = Path(target.name) if target.parent.resolve() == link.parent.resolve() else target.resolve()
    staged = link.with_name(f".{link.name}.{os.getpid()}")
    if staged.is_symlink():
        staged.unlink()
    staged.symlink_to(pointed, target_is_directory=True)
    os.replace(staged, link)
    return True


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class Launcher:
    """Starts, watches and stops the processes of one session."""

    def __init__(self, cfg: LaunchConfig, say: Callable[[str], None] = print, progress: bool = True) -> None:
        from world import load_scenario

        self.cfg = cfg
        self.say = say
        self.progress = progress
        world_cfg = load_scenario(cfg.scenario)
        if world_cfg.n_uavs != cfg.agents:
            raise ValueError(f"scenario {cfg.scenario!r} has {world_cfg.n_uavs} UAVs, but --agents is {cfg.agents}")
        self.out = Path(cfg.out)
        self.creds = self.out / "creds"
        self.logs = self.out / "logs"
        protocol = "tls" if cfg.tls else "tcp"
        self.endpoint = cfg.listen or f"{protocol}/127.0.0.1:{cfg.port or free_port()}"
        self.connect = self.endpoint.replace("0.0.0.0", "127.0.0.1")
        from swarm.fabric.tls import is_tls

        self.tls_args = ["--tls"] if is_tls(self.endpoint) else []
        """Given to every process it starts: each refuses a link that is not TLS."""
        self.children: dict[str, Child] = {}
        self.status: dict[str, Any] = {}
        self.episodes: list[dict[str, Any]] = []
        self.restarts = 0
        self.world_restarts = 0
        self.world_state = self.out / "world" / "state.jsonl"
        """The world's checkpoint, which a restarted world resumes from."""
        self.recorder_exit: int | None = None
        """The recorder's exit status if it exited before the end of the session."""
        self.vehicles_at_end: dict[str, str] = {}
        """HITL: each gateway's and emulator's last word on its vehicle ('landed'; 'stopped disarmed, ...')."""
        self._steps_limit: int | None = cfg.steps
        """World steps the session runs (train mode: the learner config's), for the progress bar's total."""
        self._stop = threading.Event()
        self._abort = threading.Event()
        self._lock = threading.Lock()
        self.board = None
        """Train mode: the world's events as TensorBoard figures in the run folder (training.tensorboard)."""

    def stop(self) -> None:
        """End the session (the HITL vehicles land first); called again, the gateways stop without waiting."""
        if self._stop.is_set():
            self._abort.set()
        self._stop.set()

    # --- the processes -------------------------------------------------------------------------------

    def _router(self) -> Child:
        args = [
            "router",
            "--run",
            self.cfg.run,
            "--agents",
            str(self.cfg.agents),
            "--listen",
            self.endpoint,
            "--creds-dir",
            str(self.creds),
            *self.tls_args,
        ]
        if self.cfg.policy == "sp":
            args.append("--central")
        if self.cfg.hitl:
            args.append("--gateways")
        return Child("router", args, self.logs / "router.log")

    def _viewer(self) -> Child:
        cfg = self.cfg
        args = ["view", "--run", cfg.run, "--creds-dir", str(self.creds), "--connect", self.connect, "--listen",
                str(cfg.view), "--agents", str(cfg.agents), "--scenario", str(cfg.scenario), *self.tls_args]
        return Child("viewer", args, self.logs / "viewer.log")

    def _recorder(self) -> Child:
        cfg = self.cfg
        args = ["record", "--run", cfg.run, "--out", str(cfg.record), "--creds-dir", str(self.creds), "--connect",
                self.connect, "--agents", str(cfg.agents), "--scenario", cfg.scenario, "--overwrite", *self.tls_args]
        return Child("recorder", args, self.logs / "recorder.log")

    def _vehicles(self) -> list[Child]:
        """HITL: per UAV, a PX4 emulator (with --emulate) and the gateway that flies it.

        Each gateway's geofence is the scenario's city in its own local frame (``--scenario``: its start is the
        scenario's start for its UAV) and it climbs to that start's height; it retraces its path back to the start
        at one waypoint per world step between episodes. An emulator flies fast enough to cover a step in one.
        """
        from world import load_scenario

        world = load_scenario(self.cfg.scenario)
        step_s = 1.0 / self.cfg.rate_hz
        speed = max(5.0, 1.25 * world.step_horizontal_m / step_s)
        climb = max(3.0, 1.25 * world.step_vertical_m / step_s)
        land = max(0.7, 0.7 / step_s)  # PX4's MPC_LAND_SPEED at 1 Hz, faster with a faster world
        children = []
        for i in range(self.cfg.agents):
            if self.cfg.emulate:
                port = free_port()
                children.append(Child(f"px4-{i}", [
                    "px4-emulator", "--mavlink", f"udpout:127.0.0.1:{port}", "--speed", f"{speed:g}",
                    "--climb", f"{climb:g}", "--land-speed", f"{land:g}",
                ], self.logs / f"px4-{i}.log"))
                url = f"udpin:127.0.0.1:{port}"
            else:
                url = self.cfg.mavlink[i]
            sysid = self.cfg.target_sysid.get(i, 1)
            if self.cfg.emulate:
                children[-1].args += ["--sysid", str(sysid)]
            children.append(Child(f"gateway{i}", [
                "gateway", "--uav", str(i), "--mavlink", url, "--target-sysid", str(sysid),
                "--scenario", str(self.cfg.scenario),
                "--return-step", f"{step_s:g}", "--land-timeout", f"{GATEWAY_LAND_TIMEOUT_S:g}",
                "--run", self.cfg.run, "--connect", self.connect, "--creds-dir", str(self.creds), *self.tls_args,
            ], self.logs / f"gateway{i}.log"))
        return children

    def _agent(self, uav: int | None, train_toml: Path | None) -> Child:
        cfg = self.cfg
        args = [
            "agent",
            "--run",
            cfg.run,
            "--mode",
            cfg.mode,
            "--connect",
            self.connect,
            "--creds-dir",
            str(self.creds),
            "--checkpoint-dir",
            str(self.out / "agents"),
            "--world-timeout-s",
            str(self._agent_world_timeout_s()),
            "--checkpoint-every",
            str(cfg.checkpoint_every),
            *self.tls_args,
        ]
        if uav is None:
            args += ["--central", "--num-uavs", str(cfg.agents)]
            name = "central"
        else:
            args += ["--uav", str(uav)]
            name = f"uav{uav}"
        if cfg.mode == "train":
            args += ["--train-config", str(train_toml)]
        else:
            args += ["--policy", str(self._policy_file(uav))]
        return Child(name, args, self.logs / f"{name}.log")

    def _agent_world_timeout_s(self) -> float:
        """HITL: the world sends no observation while the vehicles fly back to their starts between episodes, which
        it waits for up to its return_timeout_s; the agents wait as long."""
        if not self.cfg.hitl:
            return self.cfg.world_timeout_s
        from world.server import ServerConfig

        return max(self.cfg.world_timeout_s, ServerConfig.return_timeout_s + 60.0)

    def _camera_warning(self) -> str | None:
        """Whether the policies flown were trained with another camera than the scenario's (from the folder's
        manifest; a folder without one is not checked)."""
        from world.config import camera_mismatch, load_scenario

        folder = self._policy_file(0 if self.cfg.policy != "sp" else None).parent
        try:
            trained = json.loads((folder / "manifest.json").read_text())["scenario"]
            config = load_scenario(str(self.cfg.scenario))
        except (OSError, ValueError, KeyError, TypeError):
            return None
        return camera_mismatch(trained, config)

    def _policy_file(self, uav: int | None) -> Path:
        if self.cfg.policy_dir is None:
            from agents.policies import policy_dir

            folder = policy_dir(str(self.cfg.scenario))
        else:
            folder = Path(self.cfg.policy_dir)
        name = "central.pt" if uav is None else f"uav{uav}.pt"
        path = folder / name
        if not path.exists():
            raise FileNotFoundError(f"no policy {path} for {'central' if uav is None else f'uav{uav}'}")
        return path

    def _world(self, steps: int | None) -> Child:
        cfg = self.cfg
        args = [
            "world",
            "serve",
            "--run",
            cfg.run,
            "--scenario",
            cfg.scenario,
            "--seed",
            str(cfg.seed),
            "--creds-dir",
            str(self.creds),
            "--lockstep-timeout-s",
            str(cfg.lockstep_timeout_s),
            *self.tls_args,
        ]
        if cfg.router:
            args += ["--connect", self.connect]
        else:
            # The router of the run: started first, it waits for the others, and serves them until stopped last.
            args += ["--listen", self.endpoint, "--wait-agents-s", f"{WORLD_ROUTER_WAIT_S:g}",
                     "--linger-s", f"{WORLD_ROUTER_LINGER_S:g}"]
            if cfg.policy == "sp":
                args.append("--central")
            if cfg.hitl:
                args.append("--gateways")
        if steps is not None:
            args += ["--steps", str(steps)]
        if cfg.episodes is not None:
            args += ["--episodes", str(cfg.episodes)]
        if cfg.render_workers and not cfg.hitl:
            args += ["--render-workers", str(cfg.render_workers)]
        if cfg.rate_hz is not None:
            args += ["--rate", str(cfg.rate_hz)]
        # A training world restarted from its checkpoint takes the action behind each early frame from it (written
        # before the frame went out), so early release and restarts go together.
        if not cfg.early_release:
            args.append("--no-early-release")
        if cfg.trace is not None:
            args += ["--trace", str(cfg.trace)]
        if cfg.hitl:
            args += ["--pose-source", "telemetry"]
        elif cfg.world_restarts:
            args += ["--state", str(self.world_state)]
        return Child("world", args, self.logs / "world.log")

    def _train_config(self) -> tuple[Path | None, int | None]:
        cfg = self.cfg
        if cfg.mode != "train":
            return None, cfg.steps
        from training.config import make_config

        changes = dict(cfg.train_overrides)
        changes.update(policy=cfg.policy, scenario=cfg.scenario, seed=cfg.seed)
        if cfg.steps is not None:
            changes["steps"] = cfg.steps
        tcfg = make_config(cfg.algo, cfg.preset, **changes)
        path = self.out / "train.toml"
        tcfg.write_toml(path)
        return path, tcfg.steps

    # --- the session ---------------------------------------------------------------------------------

    def run(self) -> dict[str, Any]:
        if self.cfg.mode == "train" and (self.out / "agents").exists():
            raise ValueError(
                f"{self.out} already holds a training session (its agents' checkpoints): "
                "choose another --run or --out, or remove that folder"
            )
        used = self.out.is_dir() and any(self.out.iterdir())
        if (used or (self.out.exists() and not self.out.is_dir())) and not self.cfg.overwrite:
            raise ValueError(
                f"{self.out} already holds a session: give another --out (or leave --out out: each launch gets "
                "a new folder), or --overwrite to replace what it holds"
            )
        if self.cfg.record is not None and Path(self.cfg.record).exists() and not self.cfg.overwrite:
            raise ValueError(f"{self.cfg.record} already exists: give another --record, or --overwrite")
        uavs = [None] if self.cfg.policy == "sp" else list(range(self.cfg.agents))
        if self.cfg.mode == "fly":
            for uav in uavs:
                self._policy_file(uav)  # a missing policy is an error before any process starts
            warning = self._camera_warning()
            if warning:
                self.say(f"warning: {warning}")
        self.out.mkdir(parents=True, exist_ok=True)
        if self.cfg.latest is not None and not point_link(self.cfg.latest, self.out):
            self.say(f"{self.cfg.latest} is not a link: left as it is")
        train_toml, steps = self._train_config()
        if self.cfg.mode == "train":
            from training.tensorboard import SessionBoard

            self.board = SessionBoard(self.out, self.cfg.agents)
        self.world_state.unlink(missing_ok=True)  # an earlier session's (--overwrite): never resumed
        started = time.monotonic()
        try:
            # The run's router first: a separate one, or the world itself (which then waits for the others).
            hub = self._start(self._router(), 30.0) if self.cfg.router else self._start(self._world(steps), 60.0)
            self.say(f"{hub.name} (pid {hub.pid}): {hub.ready_line}")
            if self.cfg.record is not None:
                recorder = self._start(self._recorder(), 60.0)
                self.say(f"recorder (pid {recorder.pid}): {recorder.ready_line}")
            if self.cfg.view is not None:
                viewer = self._start(self._viewer(), 60.0)
                self.say(f"viewer (pid {viewer.pid}): {viewer.ready_line}")
            self._steps_limit = steps
            self._watch(lambda: self._start_agents_and_world(uavs, train_toml, steps))
        finally:
            self._stop_all()
            if self.board is not None:
                self.board.close()
        outcomes = [o for e in self.episodes for o in e.get("outcomes", {}).values()]
        return {
            "episodes": len(self.episodes),
            "successes": sum(1 for e in self.episodes if e.get("success")),
            "flights": len(outcomes),
            "arrivals": outcomes.count("arrived"),
            "vehicles_at_end": dict(self.vehicles_at_end),
            "not_landed": not_landed(self.vehicles_at_end),
            "status": self.status,
            "restarts": self.restarts,
            "world_restarts": self.world_restarts,
            "wall_s": round(time.monotonic() - started, 1),
            "recording": self._coverage(),
        }

    def _coverage(self) -> dict[str, Any] | None:
        """What the recording holds of the session: episodes recorded of those run, drops, finished or not."""
        if self.cfg.record is None:
            return None
        path = Path(self.cfg.record)
        found: dict[str, Any] = {
            "path": str(path),
            "recorder_exit": self.recorder_exit,
            "episodes_run": len(self.episodes),
        }
        if not path.exists():
            return found | {"exists": False, "episodes_recorded": 0}
        from swarm.recording.inspection import inspect_recording

        try:
            inspection = inspect_recording(path)
        except (OSError, ValueError) as exc:
            return found | {"exists": True, "episodes_recorded": 0, "error": str(exc)}
        return found | {
            "exists": True,
            "episodes_recorded": len(inspection.ended_episodes),
            "finished": inspection.finished,
            "dropped": sum(inspection.dropped.values()),
            "malformed": inspection.malformed,
            "undrawn": inspection.undrawn,
        }

    def _start_agents_and_world(self, uavs: list[int | None], train_toml: Path | None, steps: int | None) -> Child:
        """The agents, the HITL vehicles, then the world (already started when it is the router); the world."""
        # All at once, so that their imports and policy loads share the cores; the world steps only once every
        # agent is there, so the order in which they get ready changes nothing. Their ready lines keep UAV order.
        agents = [self._agent(uav, train_toml) for uav in uavs]
        for agent in agents:
            self.children[agent.name] = agent
            agent.start()
        for agent in agents:
            agent.wait_ready(60.0)
            self.say(f"{agent.name} (pid {agent.pid}): {agent.ready_line}")
        if self.cfg.hitl:
            # Last before the world steps, and all at once: a gateway in the air without actions lands after its
            # land_after_s, so the vehicles take off only once everything but the world is up.
            vehicles = self._vehicles()
            for group in ([c for c in vehicles if c.name.startswith("px4-")],
                          [c for c in vehicles if c.name.startswith("gateway")]):
                for child in group:
                    self.children[child.name] = child
                    child.start()
                for child in group:
                    child.wait_ready(90.0)
                    self.say(f"{child.name} (pid {child.pid}): {child.ready_line}")
        if not self.cfg.router:
            return self.children["world"]
        world = self._start(self._world(steps), 60.0)
        self.say(f"world (pid {world.pid}): {world.ready_line}")
        return world

    def _start(self, child: Child, ready_s: float) -> Child:
        self.children[child.name] = child
        child.start()
        child.wait_ready(ready_s)
        return child

    def _watch(self, start_world: Callable[[], Child]) -> None:
        """Listen to the world's status and events (as the read-only recorder role), then start the agents and the
        world (which steps once they are all there) and supervise.

        The subscriptions come first, so that not even the first episode's end is missed.
        """
        from swarm.fabric import codec, keyspace, open_session

        with open_session("recorder", self.cfg.run, [self.connect], self.creds) as session:
            subs = [
                session.declare_subscriber(keyspace.world_key(self.cfg.run, "status"), self._on_json(codec)),
                session.declare_subscriber(keyspace.world_key(self.cfg.run, "events"), self._on_json(codec)),
            ]
            try:
                self._supervise(start_world())
            finally:
                for sub in subs:
                    sub.undeclare()

    def _on_json(self, codec) -> Callable[[Any], None]:
        def on_sample(sample: Any) -> None:
            try:
                msg = codec.decode_json_message(sample.payload.to_bytes(), run=self.cfg.run)
            except codec.DecodeError:
                return
            with self._lock:
                if self.board is not None:
                    (self.board.status if msg.kind == "status" else self.board.event)(msg.body)
                if msg.kind == "status":
                    self.status = msg.body
                elif msg.body.get("event") == "episode_end":
                    self.episodes.append(msg.body)
                    self.say(_episode_line(msg.body))

        return on_sample

    def _supervise(self, world: Child) -> None:
        from tqdm import tqdm

        total, unit = progress_plan(self._steps_limit, self.cfg.episodes)
        bar = tqdm(total=total, unit=unit, dynamic_ncols=True, leave=True, disable=not self.progress, mininterval=0.5)
        try:
            while not self._stop.wait(0.2):
                if run_over(world):
                    break
                if not world.alive():
                    if self._restart_world(world):
                        continue
                    break
                recorder = self.children.get("recorder")
                if recorder is not None and self.recorder_exit is None and not recorder.alive():
                    self.recorder_exit = recorder.returncode()
                    with self._lock:
                        episode = self.status.get("episode", "?")
                    self.say(
                        f"recorder exited with status {self.recorder_exit} during episode {episode}: the recording "
                        f"stops there; the session goes on ({recorder.last_lines(2).strip()})"
                    )
                for name, child in list(self.children.items()):
                    if not (name.startswith("uav") or name == "central") or child.alive():
                        continue
                    if self.cfg.restart_agents:
                        self.say(f"{name} exited with status {child.returncode()}; restarting it from its checkpoint")
                        self.restarts += 1
                        child.start()
                self._show_progress(bar, unit)
        finally:
            self._show_progress(bar, unit)
            bar.close()
        code = world.returncode()
        if code not in (None, 0):
            raise RuntimeError(f"the world exited with status {code}: {world.last_lines()}")

    def _restart_world(self, world: Child) -> bool:
        """Start a world that died again, from its checkpoint, if restarts are left; whether it was."""
        code = world.returncode()
        if code == 0 or self.world_restarts >= self.cfg.world_restarts or self.cfg.hitl or self._stop.is_set():
            return False
        self.world_restarts += 1
        with self._lock:
            where = f"episode {self.status.get('episode', '?')} step {self.status.get('step', '?')}"
        # A world that died before its first checkpoint starts the run afresh.
        resume = ("step" if self.cfg.mode == "train" else "episode") if self.world_state.exists() else None
        self.say(f"world exited with status {code} during {where}; restarting it "
                 f"({self.world_restarts} of {self.cfg.world_restarts}"
                 + (f", resuming at the {'same step' if resume == 'step' else 'next episode'})" if resume else ")"))
        if "--resume" in world.args:  # appended last, by an earlier restart
            world.args = world.args[: world.args.index("--resume")]
        if resume:
            world.args += ["--resume", resume]
        world.start()
        try:
            world.wait_ready(120.0)
        except RuntimeError as exc:
            self.say(str(exc))  # exited again or not ready: the next turn of the watch sees it
            return True
        self.say(f"world (pid {world.pid}): {world.ready_line}")
        return True

    def _show_progress(self, bar: Any, unit: str) -> None:
        with self._lock:
            status, ended = dict(self.status), len(self.episodes)
        if not status:
            return
        done = ended if unit == "episode" else int(status.get("total_steps", 0))
        if done > bar.n:
            bar.update(done - bar.n)
        bar.set_postfix_str(_status_line(status), refresh=False)
        bar.refresh()

    def _stop_all(self) -> None:
        last = ("world", "recorder", "viewer", "router")
        gateways = [n for n in self.children if n.startswith("gateway")]
        emulators = [n for n in self.children if n.startswith("px4-")]
        first = [n for n in self.children if n not in (*last, *gateways, *emulators)]
        hub = "router" if self.cfg.router else "world"
        if self.cfg.router:
            first.insert(0, "world")
        elif "world" in self.children:
            self._end_run(self.children["world"])  # it stops stepping, and routes on for the others' last words
        for name in first:
            child = self.children.get(name)
            if child is not None:
                child.stop()
        self._land_vehicles(gateways)
        for name in [*emulators, "recorder", "viewer", hub]:
            child = self.children.get(name)
            if child is not None:
                child.stop()
        for name in [*gateways, *emulators]:
            self.vehicles_at_end[name] = _last_word(self.children[name], name)


    def _end_run(self, world: Child) -> None:
        """One hop: end the world's run (one SIGINT) but keep its router up; a world that does not end it in time is
        stopped altogether."""
        if not world.alive() or run_over(world):
            return
        world.signal(signal.SIGINT)
        deadline = time.monotonic() + self.cfg.lockstep_timeout_s + 15.0
        while world.alive() and not run_over(world) and time.monotonic() < deadline:
            time.sleep(0.05)
        if world.alive() and not run_over(world):
            world.stop()

    def _land_vehicles(self, gateways: list[str]) -> None:
        """One SIGINT to every gateway at once (each lands its vehicle and waits for the disarm), then wait for them
        all; only one still running after that gets the next signals (a second SIGINT stops a gateway at once)."""
        running = [self.children[n] for n in gateways if self.children[n].alive()]
        if running:
            self.say(f"landing {len(running)} vehicle(s)")
        for child in running:
            child.signal(signal.SIGINT)
        deadline = time.monotonic() + GATEWAY_LAND_TIMEOUT_S + 15.0
        aborted = False
        while any(child.alive() for child in running) and time.monotonic() < deadline:
            if self._abort.is_set() and not aborted:
                aborted = True
                self.say("stopping the gateways at once, without waiting for the landings")
                for child in running:
                    if child.alive():
                        child.signal(signal.SIGINT)
            time.sleep(0.1)
        for child in running:
            if child.alive():
                self.say(f"{child.name} still running after the landing time: stopping it")
            child.stop(timeout_s=3.0)


def run_over(world: Child) -> bool:
    """Whether the world printed its summary (``world: N steps, ...``): its run is over, its router may serve on."""
    return any(line.startswith("world: ") and " steps, " in line for line in list(world.tail))


def _last_word(child: Child, name: str, wait_s: float = 2.0) -> str:
    """What a stopped gateway (``gateway I: landed``) or emulator (``px4-emulator S/C: stopped disarmed, ...``) said
    last about its vehicle; 'unknown' if it said nothing."""
    prefix = f"gateway {name[len('gateway'):]}: " if name.startswith("gateway") else "px4-emulator "
    deadline = time.monotonic() + wait_s
    while True:
        said = [line for line in list(child.tail) if line.startswith(prefix) and (
            name.startswith("gateway") or ": stopped " in line)]
        if said:
            return said[-1].split(": ", 1)[1]
        if time.monotonic() > deadline or child.process is None:
            return "unknown"
        time.sleep(0.05)  # the log pump may still be reading the last lines


def not_landed(vehicles_at_end: dict[str, str]) -> list[str]:
    """The vehicles not known to be landed and disarmed at the end of a HITL session: a gateway whose last status
    is not 'landed', an emulator stopped armed, or either saying nothing."""
    return sorted(
        name for name, word in vehicles_at_end.items()
        if not (word == "landed" if name.startswith("gateway") else word.startswith("stopped disarmed"))
    )


def hitl_line(summary: dict[str, Any]) -> str:
    """One line on a HITL session: the UAV flights that arrived and how the vehicles ended."""
    flights, arrivals = summary.get("flights", 0), summary.get("arrivals", 0)
    share = f" ({arrivals / flights:.2f})" if flights else ""
    left = summary.get("not_landed") or []
    ending = "every vehicle landed and disarmed" if not left else f"NOT landed and disarmed: {', '.join(left)}"
    return f"HITL: {arrivals} of {flights} UAV flights arrived{share}; {ending}"


def coverage_line(recording: dict[str, Any]) -> str:
    """One line on what a session's recording holds of it."""
    ran, recorded = recording.get("episodes_run", 0), recording.get("episodes_recorded", 0)
    parts = [f"recording {recording['path']}: {recorded} of {ran} episodes recorded"]
    if not recording.get("exists", True):
        parts.append("no file")
    elif recording.get("error"):
        parts.append(f"unreadable ({recording['error']})")
    else:
        parts.append("finished" if recording.get("finished") else "NOT finished")
        parts.append(f"{recording.get('dropped', 0)} dropped, {recording.get('malformed', 0)} malformed messages")
        if recording.get("undrawn"):
            parts.append(f"{recording['undrawn']} recorded but not drawn")
    if recording.get("recorder_exit") is not None:
        parts.append(f"the recorder exited early with status {recording['recorder_exit']}")
    return "; ".join(parts)


def progress_plan(steps: int | None, episodes: int | None) -> tuple[int | None, str]:
    """What the progress bar counts, and up to what: world steps when the session has a step limit, else
    episodes when it has an episode limit (then the bar has a total and an ETA), else steps without a total."""
    if steps is not None:
        return steps, "step"
    if episodes is not None:
        return episodes, "episode"
    return None, "step"


def _status_line(status: dict[str, Any]) -> str:
    """The bar's postfix: where the world is (the bar itself shows the one rate, and the ETA)."""
    rate = status.get("success_rate")
    return (
        f"episode {status.get('episode')} step {status.get('step')} | "
        f"success {'-' if rate is None else f'{rate:.2f}'} | missed {status.get('missed_actions', 0)}"
    )


def _episode_line(body: dict[str, Any]) -> str:
    outcomes = ", ".join(f"{k}={v}" for k, v in sorted(body.get("outcomes", {}).items()))
    verdict = "success" if body.get("success") else "failure"
    return f"episode {body.get('episode')}: {verdict} in {body.get('steps')} steps ({outcomes})"
