"""What every command and writer shares: atomic writes and file hashes (``atomic``), the
commands' ``main`` with its signals and one-line errors (``command_main``, ``os_signals``), output
paths checked before the work (``output_paths``), the configs' number checks (``config_checks``)
and where the shipped files are (``assets_path``)."""
