"""Reading and writing volumes, polydata, segmentations, markups, tables and FreeSurfer files; the input gates."""
