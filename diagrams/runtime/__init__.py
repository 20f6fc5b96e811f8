"""The study layer's plumbing: rollout pools and their backends (local processes, Ray), the
artifact cache, the jobs' command line, atomic outputs and diagram pictures."""
