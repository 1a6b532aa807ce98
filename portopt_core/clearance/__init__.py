"""Whole-robot clearance: the robot's capsules against the table and the patient's body,
checked along a run, and its summary per port of a search document."""
