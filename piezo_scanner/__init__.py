"""piezo_scanner: an emulated piezoelectric tube scanner (Bhikkaji, Ratnam, Fleming, Moheimani, IEEE
TCST 2007).

Layers, each importing only those before it:

* ``core``: the paper's mathematics (plant models, PVPF design, closed-loop analysis), parameter
  files;
* ``instrument``: the emulated instrument, the scan references, the lock-step loop, the offline
  simulator;
* ``recordings``: CDR bytes, MCAP written and read, recordings read back and analysed;
* ``ident``: frequency responses and fits;
* ``ros``: the nodes and the graph (the only layer with rclpy at its heart);
* ``app``: the command line, the report, images and plots.

``core``, ``instrument`` and ``ident`` never import rclpy or matplotlib.
"""

__version__ = "0.1.0"
