name: medium
folder: medium
