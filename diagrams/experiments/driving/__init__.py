"""The driving jobs' stages: identification data and its metrics, the online study and its
adaptive expert, the figures and report, and the speed figures."""
