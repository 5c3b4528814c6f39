"""Digital Clay: control, simulation and analysis for hydraulic pin-array shape displays.

Start with :meth:`Device.simulated`::

    import digital_clay
    dev = digital_clay.Device.simulated(rows=1, cols=1, device="gt-5x5", seed=0)
    dev.open_loop(row_duty=[0.5])
    dev.run(0.2)
    print(dev.read().heights_m)
"""

from ._devices import load_device
from .device import Device, Reading, Truth
from .recording import Recording, load_recording

__all__ = ["Device", "Reading", "Truth", "Recording", "load_device", "load_recording"]
__version__ = "0.1.0"
