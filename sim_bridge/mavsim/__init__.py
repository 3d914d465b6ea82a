"""``fts-sim``: one process hosting N simulated multirotors that speak MAVLink 2 like PX4 or
ArduPilot SITL (endpoints, modes, streams, setpoint rules, failsafes), flying the batch
simulator's plant and wind (``sim_bridge.plant``, ``sim_bridge.wind``). See docs/mavsim.md.
"""
