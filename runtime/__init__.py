"""Car-following velocity control: the torch-free layer.

The contracts of one step (``contracts``), the paper's constants (``constants``), kinematics,
the simulated car (``plant``) and the batch simulator (``simulation``), the fixed-step 10 Hz loop
(``loop``, ``ratekeeper``, ``controller_call``) and its Rerun logging (``rerun_log``), and
``cf-runtime`` (``cli``); its rooms: ``safety`` (supervisor, envelope, cruise, the driver's
controls), ``scoring`` (reward, metrics, quality bars), ``controllers``, ``data``, ``scenarios``,
``platoon`` and ``common`` (what every command shares). Nothing in this package imports torch,
so the runtime installs and runs without it.
"""

__version__ = "0.1.0"
