"""Processor in the loop: the generated C controller as firmware on an emulated Cortex-M4F
(QEMU's ``mps2-an386``), fed the DBC's CF_SENSOR frames over its UART and answering with
CF_ACCEL_CMD frames, closed loop with the Python runtime's replay (``cf-pil``)."""
