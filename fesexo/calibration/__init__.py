"""fesexo.calibration"""
