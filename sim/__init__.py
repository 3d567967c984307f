"""SITL world: JSBSim multirotor, PX4-like autopilot, MAVLink endpoint, camera stub, worlds."""
