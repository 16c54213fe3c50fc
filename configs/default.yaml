# The default scene and pipeline params. Each top-level section is read by the stage(s)
# that declare it (see `poke dag`); an unknown key is an error that names its line.
# The stages arrive with later issues; until then this file has no sections.
