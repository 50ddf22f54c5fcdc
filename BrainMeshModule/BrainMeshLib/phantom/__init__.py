"""The digital head phantom: anatomy, MRI contrasts, vessels and their ground truth."""
