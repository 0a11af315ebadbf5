"""Data files shipped with linesam (read with ``importlib.resources``)."""

#: the SYNTHETIC marina wall map (:mod:`linesam.datasets.marina.walls`)
WALLS_FILE = "marina_walls_synthetic.json"
