"""The batched V2020 tracking environment on plain MuJoCo (`tracking.TrackingEnv`): physics of N
humanoids (`physics`), reference clips and episode starts (`references`), dm_control's CoMic
reward terms and tracking error (`rewards`), named observations (`observations`); dm_control's
own tracking task, the reference it is checked against (`dm_control_tracking`)."""
