"""ReAPER, the learned policy: PointNet++ encoder, Eq.-1 heads, DAgger imitation + PPO training,
checkpoints, and the ReaperRegistrar registered as the ``reaper`` methods."""
