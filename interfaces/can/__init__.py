"""Everything on the CAN bus: the DBC (``car_following.dbc``) and its codec with the receiver's
checks (``codec``), authenticated frames (``secoc``), the bus node both ends share (``endpoint``),
the runtime's source (``source``), the driver's controls frame (``driver_frame``), fault injection
(``faults``) and the vehicle simulator (``vehicle_sim``, paced by ``vehicle_sim_run``; the
``cf-vehicle-sim`` command: ``cli``)."""
