"""`mpc-clone benchmark ...`: one module per benchmark, each measuring side by side in one process."""
