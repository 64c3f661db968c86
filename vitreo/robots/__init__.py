"""The robots of the papers, one package each: ``iorbis/`` (Chen et al. 2021), ``tum/`` (Nasseri et al.),
``two_arm/`` (Wei et al. 2007). Each has ``kinematics.py`` (the paper's kinematics as pure functions of
numpy arrays), ``model.py`` (the MjSpec builder of its scene) and ``control.py`` (every control law of
that robot, once: the environments' Cartesian action modes, the analytic experts and the safety filter
call it). Robots import the eye (:mod:`vitreo.eye`) and nothing above it."""
