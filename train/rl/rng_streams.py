"""Each agent's own random numbers, drawn from its seed alone.

Agent k draws its exploration normals, its replay-sampling uniforms, its warm-up actions,
its target-smoothing normals and its event orders from generators spawned from its own
``numpy.random.SeedSequence(seed)``, one per purpose. So an agent does exactly the same in
a population of any size as it does alone, and resuming restores exactly where each stream
was. Draws come in chunks of ``chunk`` steps (one numpy call per agent and chunk, not per
step); a chunk is refilled at the same step for every agent, whatever K is.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from runtime import constants as C

KINDS = ("explore", "replay", "warmup", "target", "events")


class AgentStreams:
    def __init__(self, seeds: Sequence[int], shapes: dict[str, tuple[int, ...]], chunk: int = 256) -> None:
        """``shapes``: per kind drawn every step ("explore", "replay", "warmup", "target"), the
        shape of one step's draw of one agent."""
        self.k, self.chunk, self.shapes = len(seeds), chunk, dict(shapes)
        self.gens = [dict(zip(KINDS, (np.random.Generator(np.random.PCG64(s))
                                      for s in np.random.SeedSequence(seed).spawn(len(KINDS)))))
                     for seed in seeds]
        self._buf = {kind: np.zeros((self.k, chunk, *shape)) for kind, shape in self.shapes.items()}
        self._pos = dict.fromkeys(self.shapes, chunk)

    def _draw(self, gen: np.random.Generator, kind: str, size: tuple[int, ...]) -> np.ndarray:
        if kind == "replay":
            return gen.random(size)
        if kind == "warmup":
            return gen.uniform(C.ACCEL_MIN_MPS2, C.ACCEL_MAX_MPS2, size)
        return gen.standard_normal(size)

    def next(self, kind: str) -> np.ndarray:
        """This step's draws of every agent, [K, *shape]: normals ("explore", "target"),
        uniforms in [0, 1) ("replay") or accelerations uniform in the paper's bounds ("warmup")."""
        if self._pos[kind] == self.chunk:
            for k, gens in enumerate(self.gens):
                self._buf[kind][k] = self._draw(gens[kind], kind, (self.chunk, *self.shapes[kind]))
            self._pos[kind] = 0
        out = self._buf[kind][:, self._pos[kind]]
        self._pos[kind] += 1
        return out

    def permutation(self, k: int, n: int) -> np.ndarray:
        """Agent k's next order of n events."""
        return self.gens[k]["events"].permutation(n)

    def state_dict(self) -> dict:
        return {"gens": [{kind: g.bit_generator.state for kind, g in gens.items()} for gens in self.gens],
                "buf": {kind: b.copy() for kind, b in self._buf.items()}, "pos": dict(self._pos)}

    def load_state_dict(self, state: dict) -> None:
        for gens, saved in zip(self.gens, state["gens"], strict=True):
            for kind, g in gens.items():
                g.bit_generator.state = saved[kind]
        for kind in self._buf:
            self._buf[kind][:] = np.asarray(state["buf"][kind])
        self._pos = {kind: int(p) for kind, p in state["pos"].items()}
