"""The compiled training loop (``train``) and what it needs: the device replay buffer (``replay``),
checkpoints (``checkpoint``), run files and progress (``metrics``), several devices (``distributed``), and
the experiments' vmapped runner (``experiment_runner``)."""
