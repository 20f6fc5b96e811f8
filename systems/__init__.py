"""Drake LeafSystems and numeric cores: plant, DDP, MPC, Bayesian policy, switch."""
