"""The St. Pere Pescador abandoned-marina dataset (Ribas et al., JFR 2008)."""
