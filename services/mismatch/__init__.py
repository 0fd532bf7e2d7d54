"""`koi mismatch`: where recordings and the simulator differ, which physics the simulator left out,
that physics modelled (a corrected model file), and the fit before and after on held-out runs."""
