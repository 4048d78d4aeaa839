"""`cf-export`: the trained actor as a float32 ONNX model and as C99 source.

One job per module: ``weights`` (the actor's numbers, from a checkpoint or a model
file), ``graph`` (the ONNX graph and the model contract's metadata), ``parity`` (each
engine against the float64 torch actor), ``provenance`` (what the run folder says),
``scoring`` (test-split metrics), ``card`` (the model card), ``codegen_c`` (the C
controller), ``cli`` (the command, ``main``). The package itself imports none of them, so
importing one module (``train.export.graph``) does not load the whole command.
"""
