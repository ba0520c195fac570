"""CarRacing's E3 stack: the track reference and the stack (``stack``), its lines (``racing_line``,
``fastest_line``), the limit laps it is measured against (``laps``), the car's measured limits
(``limits``) and the drivers a collection runs (``drivers``: random holds, the stack, pursuit)."""
