"""Controllers by name: the one place the runtime, evaluation and benchmarks pick one.

    make_controller("ddpg")                      # the shipped ONNX model
    make_controller("ddpg", model_path="x.onnx") # another exported model
    make_controller("idm")                       # IDM, Treiber et al. 2000 defaults
    make_controller("idm", model_path="p.json")  # IDM with parameters from a JSON file

Adding a controller is one line, either an entry of ``CONTROLLERS`` below (a
"module:function" string, imported only when that controller is made, so listing the
names imports nothing heavy), or at run time:

    register("acc", lambda model_path=None, **kwargs: AccController(**kwargs))

A factory takes ``model_path`` (a model or parameter file; None for its default) and
keyword arguments, and returns a ``runtime.simulation.Controller``. Nothing here
imports torch.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable

from runtime.simulation import Controller

ControllerFactory = Callable[..., Controller]

CONTROLLERS: dict[str, str | ControllerFactory] = {
    "ddpg": "runtime.controllers:make_ddpg",
    "idm": "runtime.controllers:make_idm",
    "idm-calibrated": "runtime.controllers:make_idm_calibrated",
    "acc": "runtime.acc:make_acc",
    "mpc": "runtime.mpc:make_mpc",
}
"""name -> factory, or "module:function" of a factory (resolved lazily)."""


def register(name: str, factory: str | ControllerFactory) -> None:
    """Make ``factory`` available as ``make_controller(name, ...)``. Re-registering replaces."""
    if not name or not isinstance(name, str):
        raise ValueError(f"controller name must be a non-empty string, got {name!r}")
    CONTROLLERS[name] = factory


def available_controllers() -> list[str]:
    """The registered controller names, sorted."""
    return sorted(CONTROLLERS)


def _resolve(name: str) -> ControllerFactory:
    try:
        entry = CONTROLLERS[name]
    except KeyError:
        raise ValueError(f"unknown controller {name!r}; available: {', '.join(available_controllers())}") from None
    if callable(entry):
        return entry
    module, _, attr = entry.partition(":")
    return getattr(importlib.import_module(module), attr)


def make_controller(name: str, /, model_path: str | None = None, **kwargs) -> Controller:
    """A controller by name; ``model_path`` overrides its default model/parameter file."""
    return _resolve(name)(model_path=model_path, **kwargs)


def make_ddpg(model_path: str | None = None, **kwargs) -> Controller:
    """The ONNX policy; the shipped model unless ``model_path`` names another."""
    from runtime.policy import OnnxPolicy, default_model_path

    return OnnxPolicy(model_path or default_model_path(), **kwargs)


def make_idm(model_path: str | None = None, **kwargs) -> Controller:
    """IDM; ``model_path`` is a JSON of parameters, ``kwargs`` override single ones
    (field names of ``runtime.idm.IdmParams``; ``name`` renames the controller)."""
    from runtime.idm import IdmController, IdmParams

    name = kwargs.pop("name", None)
    params = IdmParams.from_json(model_path) if model_path else IdmParams()
    if kwargs:
        params = IdmParams.from_dict(params.to_dict() | kwargs)
    return IdmController(params, name=name)


IDM_CALIBRATED_FILE = "assets/idm_calibrated.json"
"""IDM parameters calibrated on the training split (train/calibrate_baselines.py)."""


def make_idm_calibrated(model_path: str | None = None, **kwargs) -> Controller:
    """IDM with the parameters calibrated on the training split (the shipped JSON unless
    ``model_path`` names another); ``kwargs`` as for :func:`make_idm`."""
    from importlib import resources

    path = model_path or str(resources.files("runtime").joinpath(IDM_CALIBRATED_FILE))
    return make_idm(model_path=path, **{"name": "idm-calibrated", **kwargs})
