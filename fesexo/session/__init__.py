"""fesexo.session"""
