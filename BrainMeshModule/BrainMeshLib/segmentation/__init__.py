"""The head compartments from T1/T2: bias, brain extraction, tissues, CSF, ventricles, skull and scalp."""
