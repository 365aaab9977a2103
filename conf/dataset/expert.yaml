name: expert
