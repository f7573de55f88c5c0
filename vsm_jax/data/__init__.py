"""Observations: rendering depth, back-projecting it to points and normals, the dataset on
disk, and collection."""
