"""The conditional mean embedding of the transition law, its selection, RKHS norms and MMD."""

from kdrc.embedding.cme import ConditionalMeanEmbedding, QueryGram, mean_embedding, mmd
from kdrc.embedding.rkhs import RKHSNorm

__all__ = ["ConditionalMeanEmbedding", "QueryGram", "RKHSNorm", "mean_embedding", "mmd"]
