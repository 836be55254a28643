"""LIBERO simulators for the evaluator: one per slot, in-process or in its own process.

Each slot runs lerobot's own ``LiberoEnv`` (lerobot.envs.libero: the 10 settle steps after
a reset, the camera names, the relative controller, ``check_success``). A slot keeps its
simulator while consecutive episodes share a task and only moves the init-state index,
because building a LIBERO scene costs 20-30 s the first time (FACTS.md).

With ``n_envs > 1`` every slot is a spawned process (a fresh interpreter: no forked torch
threads, its own EGL context) that answers ``open`` / ``step`` requests over a pipe, so
the parent batches the policy over slots while their physics runs in parallel.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import traceback
from multiprocessing.connection import Connection, wait
from typing import Any

import numpy as np
import structlog

from dvla.eval.tasks import EpisodeSpec

log = structlog.get_logger("dvla.eval")


def _load_init_states(path: str) -> np.ndarray:
    if path.endswith(".npz"):  # LIBERO-PRO ships its init states as numpy archives
        with np.load(path) as data:
            return np.asarray(data["states"])
    import torch

    return np.asarray(torch.load(path, weights_only=False))  # nosec: LIBERO's own format


class LiberoSimulator:
    """One LIBERO environment that replays fixed init states (in whichever process)."""

    def __init__(self, image_size: int) -> None:
        from dvla.eval.libero_setup import prepare_libero

        prepare_libero()
        self.image_size = image_size
        self.env: Any = None
        self.key: tuple[Any, ...] | None = None
        self._suites: dict[str, Any] = {}

    def _build(self, spec: EpisodeSpec) -> Any:
        from lerobot.envs.libero import LiberoEnv, _get_suite

        if spec.suite not in self._suites:
            self._suites[spec.suite] = _get_suite(spec.suite)
        env = LiberoEnv(
            self._suites[spec.suite],
            spec.task_id,
            spec.suite,
            obs_type="pixels_agent_pos",
            observation_width=self.image_size,
            observation_height=self.image_size,
            init_states=True,
        )
        if spec.variant == "object":
            from dvla.eval.robustness import register_appearance_objects

            register_appearance_objects()
        if spec.bddl_file is not None:  # e.g. a robustness variant's scene and goal
            env._task_bddl_file = spec.bddl_file
        if spec.init_states_file is not None:
            env._init_states = _load_init_states(spec.init_states_file)
        env.task_description = spec.instruction
        return env

    def open(self, spec: EpisodeSpec) -> dict[str, Any]:
        """Reset to the spec's init state and seed; the first observation."""
        if self.key != spec.env_key:
            self.close()
            self.env, self.key = self._build(spec), spec.env_key
        self.env.init_state_id = spec.episode  # LiberoEnv.reset picks init state by this
        obs, _info = self.env.reset(seed=spec.seed)
        return {"obs": obs, "success": False}

    def step(self, action: np.ndarray) -> dict[str, Any]:
        obs, _reward, terminated, _truncated, info = self.env.step(np.asarray(action))
        return {
            "obs": obs,
            "success": bool(info.get("is_success", False)),
            "terminated": bool(terminated),
        }

    def close(self) -> None:
        if self.env is not None:
            self.env.close()
        self.env, self.key = None, None


def _serve(conn: Connection, image_size: int) -> None:
    """A worker process: answer (command, payload) requests until 'close'."""
    sim: LiberoSimulator | None = None
    while True:
        cmd, payload = conn.recv()
        try:
            if cmd == "close":
                if sim is not None:
                    sim.close()
                conn.send(("ok", None))
                return
            sim = sim or LiberoSimulator(image_size)
            reply = sim.open(payload) if cmd == "open" else sim.step(payload)
            conn.send(("ok", reply))
        except Exception as err:  # reported to the parent, which fails the evaluation
            conn.send(("error", f"{type(err).__name__}: {err}\n{traceback.format_exc()}"))


class InlineSlot:
    """A simulator in this process (n_envs == 1): replies are ready when submit returns."""

    def __init__(self, image_size: int) -> None:
        self.sim = LiberoSimulator(image_size)
        self._reply: dict[str, Any] | None = None

    def submit(self, cmd: str, payload: Any) -> None:
        self._reply = self.sim.open(payload) if cmd == "open" else self.sim.step(payload)

    def result(self) -> dict[str, Any]:
        reply, self._reply = self._reply, None
        assert reply is not None, "result() without a submitted request"
        return reply

    def close(self) -> None:
        self.sim.close()


class ProcessSlot:
    """A simulator in a spawned process."""

    def __init__(self, image_size: int, ctx: Any) -> None:
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_serve, args=(child, image_size), daemon=True)
        self.proc.start()
        child.close()

    def submit(self, cmd: str, payload: Any) -> None:
        self.conn.send((cmd, payload))

    def result(self) -> dict[str, Any]:
        try:
            status, reply = self.conn.recv()
        except EOFError:  # the worker died (e.g. killed for memory: ~3 GB per env)
            self.proc.join(timeout=5)
            raise RuntimeError(
                f"LIBERO env worker {self.proc.pid} exited with code "
                f"{self.proc.exitcode} mid-episode"
            ) from None
        if status != "ok":
            raise RuntimeError(f"LIBERO env worker {self.proc.pid} failed: {reply}")
        return reply

    def close(self) -> None:
        if self.proc.is_alive():
            try:
                self.conn.send(("close", None))
                self.conn.recv()
            except (OSError, EOFError):
                pass
        self.proc.join(timeout=30)
        if self.proc.is_alive():
            self.proc.kill()


Slot = InlineSlot | ProcessSlot


def make_slots(n_envs: int, image_size: int) -> list[Slot]:
    if n_envs < 1:
        raise ValueError(f"--n-envs is {n_envs}; it must be >= 1")
    if n_envs == 1:
        return [InlineSlot(image_size)]
    cores = len(os.sched_getaffinity(0))
    if n_envs >= cores:
        # Each env process wants a core for its physics and rendering, and the policy
        # runs in this one: beyond the cores, envs only take turns (see bench/eval_speed.py).
        log.warning("eval.n_envs_over_cores", n_envs=n_envs, cores=cores)
    ctx = mp.get_context("spawn")
    return [ProcessSlot(image_size, ctx) for _ in range(n_envs)]


def ready_slots(slots: dict[int, Slot], timeout: float | None = None) -> list[int]:
    """Indices of busy slots whose reply has arrived (waits for at least one)."""
    inline = [i for i, s in slots.items() if isinstance(s, InlineSlot)]
    if inline:
        return inline
    by_conn = {s.conn: i for i, s in slots.items() if isinstance(s, ProcessSlot)}
    return sorted(by_conn[c] for c in wait(list(by_conn), timeout))  # type: ignore[index]
