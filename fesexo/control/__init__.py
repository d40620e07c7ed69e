"""fesexo.control"""
