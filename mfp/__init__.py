"""mfp: fast map-free trajectory prediction.

`from mfp import Predictor` (a trained checkpoint -> global-frame predictions) is resolved on
first use, so importing the package stays free of torch, Lightning and Hydra.
"""

__version__ = "0.1.0"
__all__ = ["Predictor", "Prediction"]


def __getattr__(name: str):
    if name in __all__:
        from mfp import predictor

        return getattr(predictor, name)
    raise AttributeError(f"module 'mfp' has no attribute {name!r}")
