"""fesexo.hardware.sim"""
