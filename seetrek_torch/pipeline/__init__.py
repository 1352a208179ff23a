"""The stages composed: a video analysed once (VideoAnalysis, cacheable), encoded per question (SeeTrekResult)."""
