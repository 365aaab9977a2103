name: restricted
