name: smallscale
