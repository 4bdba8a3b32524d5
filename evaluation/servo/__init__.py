"""``trepang servo eval`` / ``tune``: seeded capture episodes of the fuzzy servo
(``services.fuzzy_servo``) in the in-process simulator (``services.simulator.world``),
with ground-truth boxes or the shipped detector (``services.detector.inference``)."""
