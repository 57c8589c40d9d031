"""The industrial box-handling task (paper §II, §III-E, §IV-D): perception, arm IK, the phase
machine that drives the locomotion policy, and the scenario runners."""
