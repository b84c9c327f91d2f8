"""What joins the stages to check them: the safety verification, the evaluation through the safety
layer, the hardware-in-the-loop runner and the simulated arm's process, fault injection and its
catalogue, sweeps, and the demo."""
