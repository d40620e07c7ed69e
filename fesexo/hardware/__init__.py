"""fesexo.hardware"""
