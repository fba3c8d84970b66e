"""`swarm-gcs`, the ground station: mission files and transfers over MAVLink, swarm commands over Zenoh.

- `swarm_companion.gcs.mission_file`: QGroundControl ``.plan`` and ``QGC WPL 110`` files;
- `swarm_companion.gcs.mission_client`: the MAVLink mission protocol, as socket-free state
  machines and a thin driver;
- `swarm_companion.gcs.swarm`: formation push, start/hold/rtl with confirmation, live status;
- `swarm_companion.gcs.cli`: the console script.
"""
