"""The deployable switch's own stages outside the studies (its benchmark)."""
