"""gaitopt.model: the physics of one half gait cycle, and the problems workers evaluate.

Pure numpy equation modules (muscle, activation, contact, ligaments, metabolics, kinematics,
geometry); ``body`` is the only module that imports pybullet.
"""
