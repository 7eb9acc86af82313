"""The runtime parts that `camrl_jax.train` composes: the run context, the env loops, the
learners, the schedules and the recorder."""
