"""The controller: OnnxPolicy, CANopen master, the fixed-rate loop, fault handling, telemetry.

Never imports torch, mujoco or dm_control: a controller box installs the base package only."""
