"""Diagram builders and the Simulator-run procedures (swing-up, demonstrations, CEM, evaluation)."""
