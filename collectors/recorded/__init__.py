"""Recorded plants: import real cars' logs (ROS 2 bags, CSV files) into lfbl logs.

``mapping`` says where each lfbl quantity is in the source and in what unit; ``sources`` reads the raw
signals; ``align`` puts them on one time grid and cuts episodes; ``state`` turns them into the LFBL
quantities (x, u, v, y, ẏ) through the vehicle geometry; ``pedals`` fits a pedal map where the car is
commanded by pedals; ``import_log`` writes the log; ``cli`` is ``lfbl-import``.
"""
