"""The TUM hybrid parallel-serial micromanipulator (Nasseri et al.): inferred-geometry kinematics, MuJoCo
model and the software-RCM control laws."""
