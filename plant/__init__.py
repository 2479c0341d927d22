"""dmpc.plant"""
