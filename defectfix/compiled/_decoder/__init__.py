"""The C reference decoder of the firmware table (``dfc.c``, ``dfc.h``) and its CPython binding."""
