"""The iORBIS (Chen et al. 2021): kinematics, MuJoCo model, tool changer, control laws and the
assembly-error self-calibration."""
