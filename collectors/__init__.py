"""Everything that produces a log: plants, the linearizing law, CarRacing's racing stack, collection, import.

``plants`` simulates (the bicycle, CarRacing) and registers every plant kind; ``control`` is the
linearizing law, its learned corrections and the linear planner and tracker; ``racing`` is CarRacing's
E3 stack (tracks, lines, limits, drivers); ``collection`` rolls episodes out and writes them
(``lfbl-collect``); ``recorded`` imports a real car's logs (``lfbl-import``). Imports point that way:
a subpackage imports only those before it.
"""

from lfbl_data.errors import exit_without_working_folder

exit_without_working_folder()  # before torch loads: its libraries abort in a deleted folder
