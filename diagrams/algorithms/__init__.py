"""The study layer's algorithms: CEM, the threshold studies, certification, statistics,
objectives, DAgger, the switching rules and the deployable study. They run Diagrams through the
runtime's pools and know no particular task."""
