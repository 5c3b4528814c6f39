"""Offline design tools: what the thesis did in MATLAB, done with numpy, scipy and
python-control. Their results go into the device file, where the real-time loop reads them.

* :func:`thesis_table_4_2`, :func:`device_parameters`, :func:`linearize` — linear pin models;
* :func:`identify` — least-squares fit of model parameters to a recording;
* :func:`pio`, :func:`dob` — force-observer design (thesis ch. 5);
* ``dclay design feedforward`` / ``dclay design observers`` write into the device file.
"""

from .identify import identify, simulate_velocity
from .models import ParameterSet, device_parameters, linearize, thesis_table_4_2
from .observers import ObserverDesignError, dob, pio

__all__ = ["ParameterSet", "thesis_table_4_2", "device_parameters", "linearize", "identify", "simulate_velocity",
           "pio", "dob", "ObserverDesignError"]
