"""Car-following velocity control: the torch-free layer.

Physics, reward, metrics, the event data layer and (later) the ONNX policy and the
fixed-step loop. Nothing in this package imports torch, so the runtime installs and
runs without it.
"""

__version__ = "0.1.0"
