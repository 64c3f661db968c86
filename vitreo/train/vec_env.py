"""Stable-baselines3 environments over several processes, several environments per process.

SB3's ``SubprocVecEnv`` runs one environment per process, and the training process only waits while they
step. ``vitreo train ppo|sac`` steps ``n_envs`` environments (4, a hyper-parameter of the run) and wants
one process per core (2 here), so :func:`grouped_subproc_vec_env` splits the environments into ``workers``
contiguous groups: the first group steps in the calling (training) process, each other group in a worker
process, each with SB3's own ``DummyVecEnv`` (auto-reset, ``terminal_observation``, seeds and options
exactly as in one process), and the results are concatenated in environment order. The training process
sends the other groups their actions and steps its own group while they step theirs: with every group in
a worker of its own (as before) it idled through every step, and a pipe round trip costs ~0.15 ms on this
machine, close to one environment step (~0.2 ms). Measured with ``vitreo bench train --scaling-only`` on the
idle 2-core machine, PPO with 2 groups over one process: 0.74-0.82 before, 0.99-1.05 with the first group
at home, against Amdahl's bound of 1.33 (in one process half of PPO's time steps the environments).
Each environment is built from the same thunk and sees the same actions as under a single
``DummyVecEnv``, so a run's trajectories — and, with the same seeds, its learning — do not depend on the
number of workers (a test checks it).
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable, Sequence

import numpy as np


def _worker(remote, parent_remote, fns_wrapper) -> None:
    from stable_baselines3.common.vec_env import DummyVecEnv

    parent_remote.close()
    try:
        venv = DummyVecEnv(fns_wrapper.var)
    except BaseException as exc:  # noqa: BLE001 - reported to the main process
        remote.send(("error", f"{type(exc).__name__}: {exc}"))
        remote.close()
        return
    remote.send(("ok", (venv.observation_space, venv.action_space, venv.render_mode)))
    try:
        while True:
            cmd, data = remote.recv()
            if cmd == "close":
                venv.close()
                remote.close()
                return
            remote.send(_answer(venv, cmd, data))
    except (EOFError, KeyboardInterrupt):  # the main process went away or was interrupted
        venv.close()


def _answer(venv, cmd: str, data):
    """``cmd`` carried out on a group's ``DummyVecEnv``: in a worker for the message it received, and in the
    training process for its own group, so both answer alike."""
    if cmd == "step":
        return venv.step(data)
    if cmd == "reset":
        seeds, options = data
        venv._seeds, venv._options = list(seeds), list(options)
        return venv.reset(), venv.reset_infos
    if cmd == "env_method":
        name, args, kwargs, indices = data
        return venv.env_method(name, *args, indices=indices, **kwargs)
    if cmd in ("get_attr", "set_attr", "env_is_wrapped"):
        return getattr(venv, cmd)(*data)
    raise RuntimeError(f"unknown command {cmd!r}")  # pragma: no cover - a programming error in this module


def _obs_concat(parts: list) -> np.ndarray | dict:
    if isinstance(parts[0], dict):
        return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    return np.concatenate(parts)


def split(n: int, k: int) -> list[range]:
    """``n`` environments in ``k`` contiguous groups of sizes differing by at most one."""
    q, r = divmod(n, k)
    out, i = [], 0
    for j in range(k):
        m = q + (1 if j < r else 0)
        out.append(range(i, i + m))
        i += m
    return out


def grouped_subproc_vec_env(env_fns: Sequence[Callable], workers: int, start_method: str | None = None):
    """A ``VecEnv`` of ``len(env_fns)`` environments stepped by ``workers`` processes (see the module
    docstring); the class is made on first use (importing SB3 is slow)."""
    return _make_class()(env_fns, workers, start_method)


_CLASS = None


def _make_class():
    global _CLASS
    if _CLASS is not None:
        return _CLASS
    from stable_baselines3.common.vec_env import DummyVecEnv
    from stable_baselines3.common.vec_env.base_vec_env import CloudpickleWrapper, VecEnv

    class _Grouped(VecEnv):
        def __init__(self, env_fns, workers, start_method=None):
            n = len(env_fns)
            if not 1 <= workers <= n:
                raise ValueError(f"workers must be between 1 and the number of environments ({n}), got {workers}")
            if start_method is None:
                # fork: the workers inherit the imported libraries instead of importing them again (seconds
                # each); the main process has run no torch thread pool yet (SB3 on the CPU, 1 thread)
                start_method = "fork" if "fork" in mp.get_all_start_methods() else "spawn"
            ctx = mp.get_context(start_method)
            self.groups = split(n, workers)
            self.remotes, self.processes = [None], [None]  # group 0: this process (self.local)
            for g in self.groups[1:]:
                remote, work_remote = ctx.Pipe()
                p = ctx.Process(target=_worker, args=(work_remote, remote,
                                                      CloudpickleWrapper([env_fns[i] for i in g])), daemon=True)
                p.start()
                work_remote.close()
                self.remotes.append(remote)
                self.processes.append(p)
            try:  # built while the workers build theirs
                self.local = DummyVecEnv([env_fns[i] for i in self.groups[0]])
            except BaseException:
                self._terminate()
                raise
            errors = []
            for remote in self.remotes[1:]:
                status, payload = remote.recv()
                if status == "error":
                    errors.append(payload)
            if errors:
                self.local.close()
                self._terminate()
                raise RuntimeError(f"an environment worker could not build its environments: {errors[0]}")
            self.closed = False
            self.waiting = False
            obs_space, act_space, render_mode = (self.local.observation_space, self.local.action_space,
                                                 self.local.render_mode)
            super().__init__(n, obs_space, act_space)
            self.render_mode = render_mode

        def _terminate(self) -> None:
            for p in self.processes[1:]:
                if p.is_alive():
                    p.terminate()
                p.join(timeout=5)

        def _locate(self, indices) -> list[tuple[int, int]]:
            """(worker, local index) of each of the global ``indices``, in their order."""
            out = []
            for i in self._get_indices(indices):
                w = next(w for w, g in enumerate(self.groups) if i in g)
                out.append((w, i - self.groups[w].start))
            return out

        def step_async(self, actions: np.ndarray) -> None:
            for remote, g in zip(self.remotes[1:], self.groups[1:]):
                remote.send(("step", actions[g.start:g.stop]))
            self._actions = actions
            self.waiting = True

        def step_wait(self):
            g = self.groups[0]
            try:  # this process's group, while the workers step theirs
                mine = _answer(self.local, "step", self._actions[g.start:g.stop])
            except BaseException:  # (Ctrl-C included) read the workers' answers so the pipes stay in step;
                for remote in self.remotes[1:]:  # a worker that stopped too (Ctrl-C reaches it) has none
                    try:
                        remote.recv()
                    except (EOFError, OSError):
                        pass
                self.waiting = False
                raise
            results = [mine, *(remote.recv() for remote in self.remotes[1:])]
            self.waiting = False
            obs, rews, dones, infos = zip(*results)
            return (_obs_concat(list(obs)), np.concatenate(rews), np.concatenate(dones),
                    [i for part in infos for i in part])

        def reset(self):
            for remote, g in zip(self.remotes[1:], self.groups[1:]):
                remote.send(("reset", ([self._seeds[i] for i in g], [self._options[i] for i in g])))
            g = self.groups[0]
            mine = _answer(self.local, "reset", ([self._seeds[i] for i in g], [self._options[i] for i in g]))
            results = [mine, *(remote.recv() for remote in self.remotes[1:])]
            obs, infos = zip(*results)
            self.reset_infos = [i for part in infos for i in part]
            self._reset_seeds()
            self._reset_options()
            return _obs_concat(list(obs))

        def close(self) -> None:
            if self.closed:
                return
            if self.waiting:
                for remote in self.remotes[1:]:
                    remote.recv()
            for remote in self.remotes[1:]:
                try:
                    remote.send(("close", None))
                except (BrokenPipeError, EOFError):
                    pass
            self.local.close()
            for p in self.processes[1:]:
                p.join(timeout=30)
            self._terminate()
            self.closed = True

        def _ask(self, cmd: str, make_args, indices) -> list:
            """Send ``cmd`` to the workers that hold ``indices``; their answers in the order of ``indices``."""
            where = self._locate(indices)
            by: dict[int, list[int]] = {}
            for w, j in where:
                by.setdefault(w, []).append(j)
            for w, local in by.items():
                if w > 0:
                    self.remotes[w].send((cmd, make_args(local)))
            answers = {w: (_answer(self.local, cmd, make_args(local)) if w == 0 else self.remotes[w].recv())
                       for w in by}
            if cmd == "set_attr":
                return []
            got = {w: dict(zip(local, answers[w])) for w, local in by.items()}
            return [got[w][j] for w, j in where]

        def get_attr(self, attr_name: str, indices=None) -> list:
            return self._ask("get_attr", lambda local: (attr_name, local), indices)

        def set_attr(self, attr_name: str, value, indices=None) -> None:
            self._ask("set_attr", lambda local: (attr_name, value, local), indices)

        def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list:
            return self._ask("env_method", lambda local: (method_name, method_args, method_kwargs, local), indices)

        def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
            return self._ask("env_is_wrapped", lambda local: (wrapper_class, local), indices)

        def get_images(self):  # pragma: no cover - training does not render
            return [None] * self.num_envs

    _CLASS = _Grouped
    return _CLASS


def default_workers(n_envs: int) -> int:
    """One worker process per core this process may run on, at most one per environment."""
    from vitreo.train.common import available_cores

    return max(1, min(available_cores(), n_envs))
