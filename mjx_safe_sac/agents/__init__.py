"""Safe SAC as pure functions: networks (``networks``), the losses and the update (``losses``), and the
Lagrange multiplier's rules (``penalizers``)."""
