# The scripted expert (compo_offline/behaviour/scripted.py): deterministic unless noise > 0.
kind: scripted
noise: 0.0            # std of the Gaussian noise added to every action entry, then clipped
