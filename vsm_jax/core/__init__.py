"""The field: the SIREN self-model, its normalisation, the field and its x-gradient, and the
losses. Knows nothing of data, robots, planning or damage."""
