"""Contact-aware iLQR over MuJoCo in an asynchronous MPC, through the PRE-PACK, INSERT and
FINE-TUNE stages."""
