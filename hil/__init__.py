"""HIL harness: stream simulated plant states to a device under test and check its torques."""
