file: dataset.yaml
field: observations
why: Only 3 observation rows (9 residuals) for 11 unknowns (probe pose, pixel spacing, cross position).
