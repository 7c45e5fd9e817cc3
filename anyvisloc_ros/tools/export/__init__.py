"""``anyvisloc export-models``: the ONNX models built from the weights in PyPI wheels.  The driver
(:mod:`.models`, runtime side: build venv, freshness, manifest) runs the torch-side scripts in
:mod:`.scripts` inside the isolated build venv; runtime code never imports those."""

__all__ = ['models']
