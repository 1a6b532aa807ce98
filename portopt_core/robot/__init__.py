"""The robot: the KUKA LBR iiwa 14 with the Micro-IGES tool (12 DOF), and its motor map."""
