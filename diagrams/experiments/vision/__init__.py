"""Learning from a camera: the camera job's settings (``config``), the DropoutVGG learners and
their DAgger rounds (``learners``), and the checks of the switching signal (``checks``)."""
