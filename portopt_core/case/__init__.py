"""The case: the scene document (schema, values, io, checks) and the patient's anatomy.

Everything a plan is made for, in the robot base frame: the torso or the skin mesh, the
organs (spheres or meshes, with their signed-distance grids), the tumour, the permitted
region and the safety margins. Nothing here knows the robot or the controller.
"""
