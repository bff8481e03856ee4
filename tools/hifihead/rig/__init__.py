"""The expression rig (paper Sec. "Expression Rigging"): ICT's FACS shapes transferred to a
completed head as the 52 ARKit blendshapes (``hifihead rig``)."""
