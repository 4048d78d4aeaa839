"""Controllers by name: the one place the runtime, evaluation and benchmarks pick one.

    make_controller("ddpg")                      # the shipped ONNX model
    make_controller("ddpg", model_path="x.onnx") # another exported model
    make_controller("idm")                       # IDM, Treiber et al. 2000 defaults
    make_controller("idm", model_path="p.json")  # IDM with parameters from a JSON file

Controllers are registered as entry points of the ``cf.controllers`` group
(``runtime.plugins``): this project's own in its ``pyproject.toml``, a third party's in
its own. Adding one is a module with a factory and one entry-point line::

    [project.entry-points."cf.controllers"]
    my-acc = "my_package.acc:make_controller"

A factory takes ``model_path`` (a model or parameter file; None for its default) and
keyword arguments, and returns a ``runtime.contracts.Controller``. Listing the names
imports nothing; nothing here imports torch.
"""

from __future__ import annotations

from collections.abc import Callable

from runtime import plugins
from runtime.contracts import Controller

ControllerFactory = Callable[..., Controller]


def available_controllers() -> list[str]:
    """The registered controller names, sorted."""
    return plugins.names(plugins.CONTROLLERS_GROUP)


def make_controller(name: str, /, model_path: str | None = None, **kwargs) -> Controller:
    """A controller by name; ``model_path`` overrides its default model/parameter file.

    An unknown name raises ``runtime.plugins.UnknownPluginError`` (a ValueError) listing
    the registered ones.
    """
    factory: ControllerFactory = plugins.load(plugins.CONTROLLERS_GROUP, name, "controller")  # type: ignore[assignment]
    return factory(model_path=model_path, **kwargs)
