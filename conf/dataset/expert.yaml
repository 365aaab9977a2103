name: expert
folder: expert
