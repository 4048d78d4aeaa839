"""The learner: DDPG populations in lockstep, their replay memory, noise, environment, training loop, model selection, checkpoints and run folders; `cf-train` (cli)."""
