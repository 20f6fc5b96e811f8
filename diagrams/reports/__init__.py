"""What the jobs show: result tables and report sections read from the metrics, figures of the
studies and Meshcat replays of their trials."""
