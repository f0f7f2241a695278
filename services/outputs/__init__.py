"""Outputs of the live system to other tools: VMC/OSC (``vmc_out``) and Rerun (``rerun_log``)."""
