file: dataset.yaml
field: format
why: format says factorcal-dataset/1.0 instead of factorcal-dataset/1.
