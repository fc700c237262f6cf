"""Recognition: cleaning, landmarks, geodesic mask, geodesics, embeddings, signatures, matchers and the gallery."""
