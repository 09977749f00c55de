"""The paper's method (``--method paper``): shape contexts -> shapemes -> PCA + GMM states ->
one count-based HMM per action, and the paper's baselines."""
