# A small run of the depth tables, for tests and a first look.
poses_per_range: 512
chunk: 256
