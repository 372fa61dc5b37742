"""TWIP balancing controller firmware: the control core and the fixed-rate loop. Never imports sim_bus."""
