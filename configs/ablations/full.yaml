# Ablation "full": the default reconstruction, unchanged (the reference row of the table).
reconstruct: {}
