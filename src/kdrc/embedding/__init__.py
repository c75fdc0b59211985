"""The conditional mean embedding of the transition law, its selection, RKHS norms and MMD;
the additive-noise model beside it."""

from kdrc.core.validation import check_is_fitted
from kdrc.embedding.additive import AdditiveNoiseModel, ResidualCheckError
from kdrc.embedding.base import BaseEstimator, clone
from kdrc.embedding.cme import ConditionalMeanEmbedding
from kdrc.embedding.gram import QueryGram
from kdrc.embedding.mmd import mean_embedding, mmd
from kdrc.embedding.rkhs import RKHSNorm

__all__ = [
    "AdditiveNoiseModel",
    "BaseEstimator",
    "ConditionalMeanEmbedding",
    "QueryGram",
    "RKHSNorm",
    "ResidualCheckError",
    "check_is_fitted",
    "clone",
    "mean_embedding",
    "mmd",
]
