"""Device drivers, the simulated rig, teleoperation and the synchronized MCAP recorder (no torch here)."""
