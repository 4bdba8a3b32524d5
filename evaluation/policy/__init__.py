"""``trepang policy eval --episodes N``: the learned policy (``services.policy.runner``, paper 000)
flown closed loop in the in-process simulator on the gaze encoder's features, against the fuzzy
servo (``evaluation.servo.episodes``) on the same seeds, with a scripted push that takes the
target out of the picture in every episode."""
