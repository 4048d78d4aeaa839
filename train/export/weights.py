"""The actor's numbers, wherever they come from: a torch actor, or an exported model.

``ActorWeights`` is what the exporters consume: the ONNX graph (``train.export.graph``)
and the C source (``train.export.codegen_c``) are both written from it, and it is read
back from an exported model's initializers, so a model whose checkpoint is gone can be
re-exported (``cf-export --from-onnx``) and its C generated from the model file alone.
Every array is float32: the values the actor holds (torch keeps its parameters in
float32), so reading them from an older float64-inside model, which stored the same
values widened to float64, is exact; ``from_onnx`` checks that.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from runtime import constants as C

OBS_OFFSET = "obs_offset"
OBS_SCALE = "obs_scale"
HIDDEN_WEIGHT = "hidden_weight"
HIDDEN_BIAS = "hidden_bias"
OUT_WEIGHT = "out_weight"
OUT_BIAS = "out_bias"
ACCEL_BOUND = "accel_bound_mps2"
ACCEL_MIN = "accel_min_mps2"
ACCEL_MAX = "accel_max_mps2"
"""Initializer names of the exported graph (the graph and the C generator both use them)."""


class WeightsError(ValueError):
    """An exported model whose initializers are not an actor's; the message says which."""


@dataclass(frozen=True)
class ActorWeights:
    """(obs - obs_offset) / obs_scale -> Linear(3, H) -> ReLU -> Linear(H, 1) -> tanh * bound."""

    obs_offset: np.ndarray
    """(3,) subtracted from (spacing_m, follower_speed_mps, relative_speed_mps)."""
    obs_scale: np.ndarray
    """(3,) divides the centred state."""
    hidden_weight: np.ndarray
    """(H, 3), torch Linear layout (out, in)."""
    hidden_bias: np.ndarray
    """(H,)"""
    out_weight: np.ndarray
    """(1, H)"""
    out_bias: np.ndarray
    """(1,)"""
    accel_bound_mps2: float = C.ACCEL_MAX_MPS2
    """tanh's output is multiplied by this (3 m/s^2)."""

    @property
    def hidden_units(self) -> int:
        return int(self.hidden_weight.shape[0])

    def arrays(self) -> dict[str, np.ndarray]:
        """Initializer name -> float32 array, in graph order."""
        return {OBS_OFFSET: self.obs_offset.reshape(1, 3), OBS_SCALE: self.obs_scale.reshape(1, 3),
                HIDDEN_WEIGHT: self.hidden_weight, HIDDEN_BIAS: self.hidden_bias,
                OUT_WEIGHT: self.out_weight, OUT_BIAS: self.out_bias,
                ACCEL_BOUND: np.float32(self.accel_bound_mps2), ACCEL_MIN: np.float32(C.ACCEL_MIN_MPS2),
                ACCEL_MAX: np.float32(C.ACCEL_MAX_MPS2)}

    @classmethod
    def from_actor(cls, actor) -> ActorWeights:
        """The weights of a ``train.rl.networks.Actor``."""
        sd = {k: v.detach().cpu().numpy().astype(np.float32) for k, v in actor.state_dict().items()}
        return cls(sd["obs_offset"].reshape(3), sd["obs_scale"].reshape(3), sd["body.0.weight"], sd["body.0.bias"],
                   sd["body.2.weight"], sd["body.2.bias"], float(actor.accel_bound_mps2))

    @classmethod
    def from_onnx(cls, model, where: str = "model") -> ActorWeights:
        """The weights held by an exported model's initializers (an ``onnx.ModelProto``)."""
        from onnx import TensorProto, numpy_helper

        names = [t.name for t in model.graph.initializer]
        missing = [k for k in (OBS_OFFSET, OBS_SCALE, HIDDEN_WEIGHT, HIDDEN_BIAS, OUT_WEIGHT, OUT_BIAS, ACCEL_BOUND)
                   if k not in names]
        if missing:
            raise WeightsError(f"{where}: not a cf-export actor graph (no initializer {', '.join(missing)})")
        if len(set(names)) != len(names):
            raise WeightsError(f"{where}: an initializer name appears twice")
        found = {}
        for t in model.graph.initializer:
            # numpy_helper.to_array resolves an external location against the working folder: a
            # model could name any file there and have its bytes copied into the C. The models
            # cf-export writes keep every weight inside the file.
            if t.data_location == TensorProto.EXTERNAL or len(t.external_data):
                raise WeightsError(f"{where}: initializer {t.name!r} keeps its data in an external file; only "
                                   "models that hold their weights inside the file are read")
            if t.data_type not in (TensorProto.FLOAT, TensorProto.DOUBLE):
                raise WeightsError(f"{where}: initializer {t.name!r} is not a float tensor (ONNX data type "
                                   f"{t.data_type})")
            try:
                found[t.name] = numpy_helper.to_array(t)
            except Exception as exc:  # a tensor whose bytes do not match its shape, and friends
                raise WeightsError(f"{where}: initializer {t.name!r} cannot be read: "
                                   f"{(str(exc).splitlines() or [type(exc).__name__])[0]}") from None
        arrays = {}
        for name, value in found.items():
            as32 = np.asarray(value, dtype=np.float32)
            if not np.array_equal(as32.astype(np.float64), np.asarray(value, dtype=np.float64)):
                raise WeightsError(f"{where}: initializer {name!r} holds values that are not float32 numbers")
            arrays[name] = as32
        hw = arrays[HIDDEN_WEIGHT]
        if hw.ndim != 2 or hw.shape[1] != 3 or hw.shape[0] < 1 or arrays[OUT_WEIGHT].shape != (1, hw.shape[0]):
            raise WeightsError(f"{where}: hidden_weight {hw.shape} / out_weight {arrays[OUT_WEIGHT].shape} are not "
                               "an actor's (H, 3) / (1, H)")
        sizes = {OBS_OFFSET: 3, OBS_SCALE: 3, HIDDEN_BIAS: hw.shape[0], OUT_BIAS: 1, ACCEL_BOUND: 1}
        wrong = [f"{k} {arrays[k].shape}" for k, n in sizes.items() if arrays[k].size != n]
        if wrong:
            raise WeightsError(f"{where}: initializers {', '.join(wrong)} are not an actor's (sizes 3, 3, H, 1, 1)")
        return cls(arrays[OBS_OFFSET].reshape(3), arrays[OBS_SCALE].reshape(3), hw, arrays[HIDDEN_BIAS].reshape(-1),
                   arrays[OUT_WEIGHT], arrays[OUT_BIAS].reshape(1), float(arrays[ACCEL_BOUND]))

    def to_actor(self):
        """A ``train.rl.networks.Actor`` (eval mode) holding these weights: the parity reference."""
        import torch

        from train.rl.networks import Actor

        actor = Actor(hidden=self.hidden_units, obs_offset=self.obs_offset.tolist(), obs_scale=self.obs_scale.tolist())
        actor.accel_bound_mps2 = self.accel_bound_mps2
        with torch.no_grad():
            actor.body[0].weight.copy_(torch.from_numpy(self.hidden_weight.copy()))
            actor.body[0].bias.copy_(torch.from_numpy(self.hidden_bias.copy()))
            actor.body[2].weight.copy_(torch.from_numpy(self.out_weight.copy()))
            actor.body[2].bias.copy_(torch.from_numpy(self.out_bias.copy()))
        return actor.eval()
