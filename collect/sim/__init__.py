"""The simulated rig: xArm6 kinematics, tabletop world, rendered cameras, GelSight simulator, scripted operator."""
