"""The two-armed Stewart-Gough + IODR robot of Wei et al. (2007): kinematics, MuJoCo model and the
eq. (32) resolved-rate control."""
