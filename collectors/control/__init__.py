"""The control law: the feedback-linearizing controller (``controller``), the learned corrections it
takes (``features`` they read, ``coverage`` of their training states, ``corrections`` the files), and the
linear planner and tracker on the linearized car (``planner``)."""
