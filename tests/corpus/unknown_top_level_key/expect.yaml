file: dataset.yaml
field: robot_model
why: dataset.yaml has a top-level key robot_model that the format does not define.
