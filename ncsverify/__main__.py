import gc

from ncsverify.cli import main

code = main()
# The process ends here. Freezing the heap spares the interpreter's final garbage collections
# over every imported module's objects (~0.4 s once numba, scipy and pandas are loaded): main
# has flushed its output and closed its files, and atexit handlers still run.
gc.freeze()
raise SystemExit(code)
