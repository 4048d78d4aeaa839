"""The same shipped model gives the same commands: the command sha256 of one shared event
and of the bundled scenarios, pinned per model. A refactoring must leave them unchanged; a
new shipped model adds its own line (with the command that produced it). Exact run to run and
on the CPUs measured (single-threaded onnxruntime; docs/reproducibility.md says where not)."""

from __future__ import annotations

import pytest

from interfaces.replay import ReplaySource
from runtime.controllers.onnx_policy import OnnxPolicy
from runtime.loop import Loop
from runtime.scenarios import scenario_events

# model sha256 -> (command sha256 of NGSIM event 0 of the loaded shared files, of the bundled scenarios)
PINNED: dict[str, tuple[str, str]] = {
    # cf-runtime --source replay --event 0 --no-rerun; CF_DATA_DIR=/nowhere cf-runtime --source replay --no-rerun
    "3fc6645de32ea0ad51af764c3563aba995654578de671f2039c95bb39d2b3209": (
        "b20d2729bac8f3e5cab0499a3bc3c2ecc69434749b62618f0b1659ddaf24b3fb",
        "7ddebd6259709ab73e5e6d01b6399fdce6d624eeb7077aca76d8f4978df0d90c",  # with the envelope (was 576460a4...)
    ),
    # the same actor re-exported as a float32 graph (cf-export --from-onnx, see MODEL_CARD.md): commands
    # within float32 rounding of the above, so new hashes. The safety envelope (on by default)
    # leaves event 0 as it was and acts in two bundled scenarios (hard_braking: the stop behind the standing
    # leader; stop_and_go: the slow phases): the scenarios' hash before it was 1db1d772c1ca960d... The
    # envelope computing in float32 (as the generated C does; branch c-envelope) moves the commands it sets
    # by float32 rounding: the scenarios' hash with its float64 rule was b13c17c84f9c9eb7...; event 0 is as it was.
    "485061f98bb0f9a34feb19cbeae2c902aa6eb72be3456c08267ae1fb3213469e": (
        "74af3beb28dbbd231b6069ba202ae52435019abdb18c363c1e98334fc685c8f8",
        "b3f1b36e8a2f91edad1ff8a681b74474610f21222041b7920ccf8ef74e7d4828",
    ),
    # the shipped default model: the population trainer's agent paper-seed3 of `cf-train --preset default
    # --out runs/final --seed 1 2 3 4 5 --personality paper relaxed standard aggressive` (MODEL_CARD.md)
    "6a797ffad4566abc492db39c48f155557cdc89c0dc5897e23bae6e5cfd06d0a2": (
        "142bb1e1b5779f13181e88e716b3a62fe4e8b671fba146dbdd1098240a1c9a2e",
        "e6c50cc61969318ed90640e6939cb60a15f991f25b4a5d85861bf93d62c4d94a",
    ),
}


def command_sha256(events) -> str:
    loop = Loop(OnnxPolicy())
    for ev in events:
        with ReplaySource(ev) as src:
            loop.run(src)
    return loop.command_sha256


@pytest.fixture(scope="module")
def pins():
    sha = OnnxPolicy().model_sha256
    assert sha in PINNED, f"the shipped model changed ({sha}): pin its command hashes in {__file__}"
    return PINNED[sha]


def test_bundled_scenarios_give_the_pinned_commands(pins):
    assert command_sha256(scenario_events()) == pins[1]


@pytest.mark.ngsim
def test_one_shared_event_gives_the_pinned_commands(pins, ngsim_events):
    assert command_sha256([ngsim_events[0]]) == pins[0]
