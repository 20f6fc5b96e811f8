# Named configs of the expert swing-up (safe-mpc-swingup --config_name NAME).

# Eight seconds from the hanging state, with a Meshcat replay.
default: {}

# Three seconds, no replay (the test suite's smoke run).
tiny: {duration: 3.0, meshcat_html: false, mpc: {horizon: 50}}
