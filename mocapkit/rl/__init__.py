"""The low-level tracking policy: V-MPO (`vmpo`), its networks (`networks`), unrolls and
evaluation in the tracking environment (`rollout`), the `train lowlevel` trainer (`lowlevel`)
and the frozen trained policy (`policy.load_lowlevel`)."""
