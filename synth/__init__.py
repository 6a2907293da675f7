"""Synthesis of labelled deflectometry captures (``defectkit.synth``); Mitsuba is imported
lazily, only by the renderer that needs it."""
