"""fesexo.analysis"""
