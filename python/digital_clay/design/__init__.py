"""Offline design tools: what the thesis did in MATLAB, done with numpy and scipy. Their
results go into the device file, where the real-time loop reads them."""
