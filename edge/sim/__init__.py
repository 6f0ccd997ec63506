"""The synthetic SubT world: tunnels, artifacts, a robot route, rendered through calib camera models."""
