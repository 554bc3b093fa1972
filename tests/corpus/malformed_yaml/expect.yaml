file: dataset.yaml
field: 'line 6, column 8'
why: A flow mapping in transforms is never closed (missing '}').
