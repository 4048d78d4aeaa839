"""Car-following velocity control: the torch-free layer.

The contracts of one step, the paper's constants, kinematics, reward and metrics, the event
data layer, the controllers (the ONNX policy, its generated C, IDM, ACC, MPC), the supervisor
and its safety envelope, adaptive cruise above the follower, the fixed-step 10 Hz loop and its
Rerun logging, the simulator, the platoon simulator and ``cf-runtime``. Nothing in this
package imports torch, so the runtime installs and runs without it.
"""

__version__ = "0.1.0"
