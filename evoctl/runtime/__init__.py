"""How evoctl's pure units run: compiled ahead of time and in the background, through a program cache, in a process
whose JAX environment (compilation cache, actor settings) is set here. evoctl.learn and evoctl.control know
nothing of this."""
