"""Retargeting source skeletons to V2020 hinge angles, with retarget reports (ground placement
is `mocapkit.kinematics.ground`)."""
