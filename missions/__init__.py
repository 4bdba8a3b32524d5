"""Scripted missions: clients of the control plane's API and of the bus, never of a service's modules.

* :mod:`missions.capture` — autonomous capture until N organisms are in (the demo's last leg);
* :mod:`missions.demo` — ``trepang demo`` / ``make demo``: the whole stack on the simulated ROV.
"""
