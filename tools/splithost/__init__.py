"""The split-host test rig: network namespaces for the vision host, the compute host and the
ground station, joined by veth links, with the real services running in them over Zenoh, and
fault injection (link down/up, SIGKILL, restart).

- `netns`: namespaces and veth links (`Topology`, `create`, `destroy`, `delete_stale`, `set_link`)
- `rig`: configs adapted from deploy/, processes in their namespaces (`Rig`, `RigOptions`, `Events`)
- `faults`: the faults with their expected outcomes (`FAULTS`, `link_down`, `kill`, `restart`...)
- `observe`: the bus observer a rig runs inside a namespace
- `cli`: `python -m tools.splithost up|down|fault NAME|status|run-loop`
"""
