"""runtime.common.config_checks.check_numbers: each refusal at its boundary, through the real configs
that use it (PlantConfig, EnvelopeConfig) and a config of its own."""

from __future__ import annotations

import math
from dataclasses import dataclass

import pytest

from runtime.common.config_checks import check_numbers
from runtime.plant import PlantConfig
from runtime.safety.envelope import EnvelopeConfig


@dataclass(frozen=True)
class Limits:
    rate_hz: float = 10.0
    delay_s: float = 0.0
    name: str = "x"

    def __post_init__(self) -> None:
        check_numbers(self, positive=("rate_hz",), non_negative=("delay_s",), not_numbers=("name",))


def test_the_boundaries_zero_is_not_positive_but_is_non_negative():
    Limits(rate_hz=1e-300, delay_s=0.0)
    with pytest.raises(ValueError, match=r"^Limits.rate_hz must be > 0, got 0.0$"):
        Limits(rate_hz=0.0)
    with pytest.raises(ValueError, match=r"^Limits.rate_hz must be > 0, got -1.0$"):
        Limits(rate_hz=-1.0)
    with pytest.raises(ValueError, match=r"^Limits.delay_s must be >= 0, got -1e-300$"):
        Limits(delay_s=-1e-300)


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf, "1.0", None])
def test_every_field_must_be_a_finite_number(value):
    with pytest.raises(ValueError, match=r"^Limits.delay_s must be a finite number, got "):
        Limits(delay_s=value)


def test_fields_that_are_not_numbers_are_left_alone():
    assert Limits(name="anything").name == "anything"

    @dataclass(frozen=True)
    class Unlisted:
        name: str = "x"

        def __post_init__(self) -> None:
            check_numbers(self)

    with pytest.raises(ValueError, match="Unlisted.name must be a finite number, got 'x'"):
        Unlisted()


@pytest.mark.parametrize("field, value, needle", [
    ("actuator_delay_s", -0.1, "PlantConfig.actuator_delay_s must be >= 0, got -0.1"),
    ("gap_noise_m", math.nan, "PlantConfig.gap_noise_m must be a finite number, got nan"),
])
def test_plant_config_refuses(field, value, needle):
    PlantConfig(**{field: 0.0})
    with pytest.raises(ValueError) as info:
        PlantConfig(**{field: value})
    assert str(info.value) == needle


@pytest.mark.parametrize("field, value, needle", [
    ("leader_brake_mps2", 0.0, "EnvelopeConfig.leader_brake_mps2 must be > 0, got 0.0"),
    ("release_jerk_mps3", -5.0, "EnvelopeConfig.release_jerk_mps3 must be > 0, got -5.0"),
    ("min_gap_m", -0.5, "EnvelopeConfig.min_gap_m must be >= 0, got -0.5"),
    ("sensor_delay_s", math.inf, "EnvelopeConfig.sensor_delay_s must be a finite number, got inf"),
])
def test_envelope_config_refuses(field, value, needle):
    with pytest.raises(ValueError) as info:
        EnvelopeConfig(**{field: value})
    assert str(info.value) == needle
    assert EnvelopeConfig(min_gap_m=0.0).min_gap_m == 0.0
