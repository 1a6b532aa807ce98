"""Simulating the task from one port: the task plan, the reach, the hierarchical QP
controller (Python and compiled paths), the organ fields and checks, and the scores."""
