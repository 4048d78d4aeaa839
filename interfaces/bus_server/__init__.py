"""``cf-bus-server``: one CAN bus shared between processes over websockets (python-can-remote's
protocol, frames only). ``server`` is the server; ``cli`` its command line."""
