# No callbacks (quick experiments, tests); checkpoints are then not written.
{}
