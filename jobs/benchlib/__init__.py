"""Benchmark code shared by the scripts in ``jobs/`` (run as scripts; never as timed tests).

Not part of the installed package: ``python jobs/bench_inmemory.py`` finds it beside the script (Python puts
the script's folder first on ``sys.path``); btfdist itself must be importable (``pip install -e .`` or
``PYTHONPATH=$PWD``, as ``jobs/gpu_session.sh`` sets it).
"""
