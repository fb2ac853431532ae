"""Harnesses shared by the tests (``tests/``) and the benchmarks (``bench/``): a real server
in a subprocess (``devkit.live_server``), headless Chromium (``devkit.browser``), scripted 3D-view
viewers (``devkit.viewers``) and the suite's CPU placement (``devkit.cpus``). Neither
``tests/`` nor ``bench/`` imports the other; both import this."""
