"""Export-side scripts of ``anyvisloc export-models``.

Everything in this folder imports torch and runs ONLY inside the isolated build venv
(``.build/export-venv``), started as ``python -m`` -less scripts by
:mod:`anyvisloc_ros.tools.export_models`.  Runtime code must never import these modules.
"""
