"""Collecting episodes into logs: exploratory policies, batched rollouts, the bicycle and CarRacing
collectors, fan-out over processes or a Ray cluster, and planning tasks as files."""
