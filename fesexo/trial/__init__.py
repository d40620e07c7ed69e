"""fesexo.trial"""
